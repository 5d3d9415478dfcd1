"""Stage 1 on real photos: fox (50 photos, 8x downscale to 135x240), tested on the 17 held-out photos.

    .venv/bin/python bench/stage1_fox.py [--work /tmp/langsurf_stage1_fox] [--iterations 1000,2000,4000,8000] [--json]

The scene folders are made in --work with links to ../shared/datasets/fox{,_heldout17} (images,
transforms.json; nothing is copied into the repository) and posed with `run_colmap(source="transforms")`
(both from the same transforms.json, so they share the world frame). Each run trains on all 50 photos
(`--eval-split none`) with the 17 as `--test-scene`; the table gives training seconds against test PSNR and SSIM.
With --curve, one run of the largest iteration count evaluates the test views every --eval-every iterations
(evaluation time excluded) and prints PSNR against training time.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from langsurf.stages.colmap import ColmapConfig, run_colmap
from langsurf.runtime import keep_freed_memory
from langsurf.stages.train import TrainConfig, TrainPaths, run_train

DATASETS = Path(__file__).resolve().parents[1].parent / "shared" / "datasets"


def prepare(work: Path) -> tuple[Path, Path]:
    folders = []
    for name in ("fox", "fox_heldout17"):
        folder = work / name
        folder.mkdir(parents=True, exist_ok=True)
        for item in ("images", "transforms.json"):
            link = folder / item
            if not link.exists():
                link.symlink_to(DATASETS / name / item)
        run_colmap(folder, ColmapConfig(source="transforms"))
        folders.append(folder / "scene.h5")
    return folders[0], folders[1]


def main() -> None:
    keep_freed_memory()  # as the langsurf command does
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("/tmp/langsurf_stage1_fox"))
    ap.add_argument("--iterations", default="1000,2000,4000,8000")
    ap.add_argument("--curve", action="store_true")
    ap.add_argument("--eval-every", type=int, default=250)
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    train_scene, test_scene = prepare(args.work)
    rows = []
    counts = [int(s) for s in args.iterations.split(",")]
    if args.curve:
        counts = counts[-1:]
    for iterations in counts:
        points = []

        def progress(task: str, done: int, total: int | None = None, **m: object) -> None:
            if "test_psnr" in m:
                points.append({"iteration": done, "seconds": round(float(m["seconds"]), 1), "cpu_seconds": round(float(m["cpu_seconds"]), 1), "test_psnr": round(float(m["test_psnr"]), 2),
                               "test_ssim": round(float(m["test_ssim"]), 4), "gaussians": m["gaussians"]})
                print(json.dumps(points[-1]), flush=True)

        config = TrainConfig(iterations=iterations, downscale=8, eval_split="none", backend=args.backend,
                             eval_every=args.eval_every if args.curve else 0)
        paths = TrainPaths(train_scene, args.work / f"fox_stage1_{iterations}.ply", test_scene=test_scene)
        r = run_train(paths, config, progress, force=True)
        row = {"iterations": r.iterations, "seconds": round(r.seconds, 1), "cpu_seconds": round(r.cpu_seconds, 1), "minutes": round(r.seconds / 60, 2), "gaussians": r.gaussians,
               "train_psnr": round(r.train_psnr, 2), "test_psnr": round(r.test_psnr, 2), "test_ssim": round(r.test_ssim, 4),
               "resolution": f"{r.width}x{r.height}", "ms_per_it": {k: round(1000 * v, 1) for k, v in r.timing.items()}, "curve": points}
        rows.append(row)
        print(json.dumps({k: v for k, v in row.items() if k != "curve"}), flush=True)
    if args.json:
        print(json.dumps({"rows": rows}))
        return
    print("iterations | minutes | gaussians | train_psnr | test_psnr | test_ssim")
    for row in rows:
        print(f"{row['iterations']} | {row['minutes']} | {row['gaussians']} | {row['train_psnr']} | {row['test_psnr']} | {row['test_ssim']}")
        for p in row["curve"]:
            print(f"   at {p['seconds'] / 60:.2f} min (it {p['iteration']}): test PSNR {p['test_psnr']} SSIM {p['test_ssim']}")


if __name__ == "__main__":
    main()
