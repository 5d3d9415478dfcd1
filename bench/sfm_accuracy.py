"""SfM acceptance on real captures: `langsurf colmap --from photos` with its defaults, compared to ground truth.

    .venv/bin/python bench/sfm_accuracy.py [fox fountain-P11 sacre_coeur] [--json] [-- extra colmap options]

Reads ../shared/datasets/<name> in place (a temporary scene folder links to the photos), runs the CLI and
prints images registered, mean reprojection error, wall and CPU time and, where ground truth exists, camera-centre
errors after a similarity (Umeyama) alignment of the recovered centres to the true ones:
fox: transforms.json centres, errors in % of the diagonal of the bounding box of the registered cameras'
true centres;
fountain-P11: Strecha .camera centres, metric (cm).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from langsurf.formats import scene as scene_format  # noqa: E402
from langsurf.importers import strecha  # noqa: E402

DATASETS = ROOT.parent / "shared" / "datasets"
# Acceptance limits of issue 2: all images registered, plus these upper bounds.
LIMITS = {
    "fox": {"median_centre_error_pct": 0.2, "max_centre_error_pct": 1.0, "mean_reprojection_error": 1.5, "seconds": 180},
    "fountain-P11": {"median_centre_error_cm": 2.0, "max_centre_error_cm": 5.0},
    "sacre_coeur": {},
}
IMAGE_FOLDERS = {"fox": "images", "fountain-P11": "images", "sacre_coeur": "mapping", "Herz-Jesus-P8": "images"}


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) minimising sum |s R src_i + t - dst_i|^2; src, dst [N, 3]."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    u, sig, vt = np.linalg.svd(b.T @ a / len(src))
    d = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        d[2, 2] = -1
    R = u @ d @ vt
    s = float(np.trace(np.diag(sig) @ d) / (a**2).sum(1).mean())
    return s, R, mu_d - s * R @ mu_s


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def true_centres(name: str) -> dict[str, np.ndarray]:
    """Image file name -> true camera centre."""
    folder = DATASETS / name
    if name == "fox":
        meta = json.loads((folder / "transforms.json").read_text())
        return {Path(f["file_path"]).name: np.asarray(f["transform_matrix"], dtype=np.float64)[:3, 3] for f in meta["frames"]}
    if (folder / "gt_dense_cameras").is_dir():
        return {f.name[: -len(strecha.SUFFIX)]: strecha.parse(f)[2] for f in strecha.camera_files(folder)}
    return {}


def run(name: str, extra: list[str]) -> dict[str, object]:
    with tempfile.TemporaryDirectory(prefix=f"sfm-{name}-") as tmp:
        data = Path(tmp)
        (data / "images").symlink_to(DATASETS / name / IMAGE_FOLDERS[name])
        start, cpu_start = time.perf_counter(), _children_cpu()
        proc = subprocess.run(
            [str(ROOT / ".venv" / "bin" / "langsurf"), "colmap", str(data), "--from", "photos", "--json", "--quiet", *extra],
            capture_output=True, text=True,
        )
        seconds, cpu = time.perf_counter() - start, _children_cpu() - cpu_start
        if proc.returncode != 0:
            return {"dataset": name, "error": proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else f"exit {proc.returncode}"}
        summary = json.loads(proc.stdout.strip().splitlines()[-1])
        scene = scene_format.read(data / "scene.h5")
    row: dict[str, object] = {
        "dataset": name,
        "images": summary["images"],
        "registered": summary["registered"],
        "points": summary["points"],
        "mean_reprojection_error": summary["mean_reprojection_error"],
        "seconds": round(seconds, 1),
        "cpu_seconds": round(cpu, 1),  # all threads; on a shared machine wall time also counts others' load
    }
    truth = true_centres(name)
    pairs = [(im.center, truth[Path(im.name).name]) for im in scene.images if Path(im.name).name in truth]
    if len(pairs) >= 3:
        est, gt = (np.array(x) for x in zip(*pairs))
        s, R, t = umeyama(est, gt)
        err = np.linalg.norm((s * (R @ est.T)).T + t - gt, axis=1)
        if name == "fox":
            diag = float(np.linalg.norm(np.ptp(gt, axis=0)))
            row.update(median_centre_error_pct=100 * float(np.median(err)) / diag, max_centre_error_pct=100 * float(err.max()) / diag)
        else:
            row.update(median_centre_error_cm=100 * float(np.median(err)), max_centre_error_cm=100 * float(err.max()))
    limits = LIMITS.get(name, {})
    row["pass"] = row["registered"] == row["images"] and all(row[k] <= v for k, v in limits.items())
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("datasets", nargs="*", default=["fox", "fountain-P11", "sacre_coeur"])
    parser.add_argument("--json", action="store_true", help="one JSON object per dataset, one per line")
    argv = sys.argv[1:]
    split = argv.index("--") if "--" in argv else len(argv)
    args, extra = parser.parse_args(argv[:split]), argv[split + 1 :]
    for name in args.datasets:
        row = run(name, extra)
        if args.json:
            print(json.dumps(row), flush=True)
        else:
            print("  ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()), flush=True)


if __name__ == "__main__":
    main()
