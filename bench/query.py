"""Speed of the 3D query and of `remove` at 100k and 1M Gaussians (issue 19 point 4).

The bench makes a stage-3 field per size: SH degree 3, 9 language channels, 3 instance channels; its
latents are those of the palette colour words (red, blue, grey, green, yellow in equal shares, plus noise
0.05) under an autoencoder fitted on the palette (tests/fields.py). Per size, interleaved repeats of
- query: text -> tabulated selection (query3d.select) -> written point cloud PLY (the CLI's path after the PLY
  is read; text encoding excluded, as the issue asks);
- exact: the same with every Gaussian's latent decoded (exact=True);
- remove: selection -> the objects' grown hulls (query3d.inside_object_hulls, as `remove`) -> the rest written
  as a Gaussian PLY;
- grid: decoding the autoencoder's relevancy grid (query3d.decode_grid), once per autoencoder: the CLI caches
  it under $LANGSURF_CACHE, so only a scene's first query pays it;
- read: reading the stage-3 PLY (reported apart: it is the same for every command).
Medians in seconds. The last line with --json: [{"gaussians", "query_s", "exact_s", "remove_s", ...}, ...].

    PYTHONPATH=. .venv/bin/python bench/query.py [--sizes 100000 1000000] [--repeats 3] [--json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from langsurf import field as field_mod
from langsurf import query3d as q3
from langsurf.formats import gaussians as ply_format
from langsurf.formats import pointcloud
from langsurf.models import autoencoder as ae
from langsurf.models import relevancy as rel
from langsurf.models.palette import PaletteEncoder
from langsurf.stages.query import dc_colour
from tests.fields import fit_palette_autoencoder

WORDS = ("red", "blue", "grey", "green", "yellow")


def make_field(n: int, model: ae.LangAutoencoder, enc: PaletteEncoder, seed: int = 0) -> ply_format.GaussianData:
    rng = np.random.default_rng(seed)
    words = ae.encode(model, np.stack([enc.encode_text(w) for w in WORDS]).astype(np.float32))  # [W, 3]
    which = rng.integers(0, len(WORDS), n)
    centres = rng.uniform(-2, 2, (len(WORDS), 3))
    lang = np.tile(words[which], (1, 3)) + 0.05 * rng.normal(size=(n, 9))
    return ply_format.GaussianData(
        means=(centres[which] + 0.3 * rng.normal(size=(n, 3))).astype(np.float32),
        sh_dc=rng.normal(size=(n, 3)).astype(np.float32), sh_rest=(0.1 * rng.normal(size=(n, 15, 3))).astype(np.float32),
        opacity_logits=rng.normal(size=n).astype(np.float32), log_scales=rng.normal(-4, 0.3, (n, 3)).astype(np.float32),
        quats=rng.normal(size=(n, 4)).astype(np.float32),
        features={"lang": lang.astype(np.float32), "ins": rng.normal(size=(n, 3)).astype(np.float32)},
    )


def query_once(data: ply_format.GaussianData, model, query, negatives, out: Path, exact: bool, grid: q3.DecodedGrid | None) -> tuple[float, int]:
    start = time.perf_counter()
    sel = q3.select(q3.split_levels(data.features["lang"]), model, query, negatives, exact=exact, grid=grid)
    pointcloud.write(out, data.means[sel.mask], dc_colour(data)[sel.mask], sel.relevancy[sel.mask])
    return time.perf_counter() - start, sel.count


def remove_once(data: ply_format.GaussianData, model, query, negatives, out: Path, grid: q3.DecodedGrid) -> float:
    start = time.perf_counter()
    sel = q3.select(q3.split_levels(data.features["lang"]), model, query, negatives, grid=grid)
    inside = q3.inside_object_hulls(data.means, data.log_scales, sel.mask)
    ply_format.write(out, field_mod.subset(data, ~inside))
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--exact-repeats", type=int, default=1, help="repeats of the exact decoding (slow: 3N decodes)")
    parser.add_argument("--text", default="red")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    torch.manual_seed(0)
    model, enc = fit_palette_autoencoder(), PaletteEncoder()
    query, negatives = enc.encode_text(args.text), rel.negative_embeddings(enc)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for n in args.sizes:
            ply_format.write(work / "stage3.ply", make_field(n, model, enc))
            times: dict[str, list[float]] = {"query_s": [], "exact_s": [], "remove_s": [], "grid_s": [], "read_s": []}
            for r in range(args.repeats):  # interleaved, so the shared machine's drift touches all alike
                t = time.perf_counter()
                data = ply_format.read(work / "stage3.ply")
                times["read_s"].append(time.perf_counter() - t)
                t = time.perf_counter()
                grid = q3.decode_grid(model)  # once per autoencoder (cached on disk by the CLI)
                times["grid_s"].append(time.perf_counter() - t)
                fast, count = query_once(data, model, query, negatives, work / "pc.ply", False, grid)
                times["query_s"].append(fast)
                if r < args.exact_repeats:
                    slow, exact_count = query_once(data, model, query, negatives, work / "pc_exact.ply", True, None)
                    assert count == exact_count, (count, exact_count)
                    times["exact_s"].append(slow)
                times["remove_s"].append(remove_once(data, model, query, negatives, work / "removed.ply", grid))
            row = {"gaussians": n, **{k: round(statistics.median(v), 4) for k, v in times.items()}, "selected": count}
            row["speedup"] = round(row["exact_s"] / row["query_s"], 1)
            rows.append(row)
    print(f"{'gaussians':>10} {'query s':>8} {'exact s':>8} {'speedup':>8} {'remove s':>9} {'grid s':>7} {'read s':>7} {'selected':>9}")
    for r in rows:
        print(f"{r['gaussians']:>10} {r['query_s']:>8.3f} {r['exact_s']:>8.3f} {r['speedup']:>7.1f}x {r['remove_s']:>9.3f} {r['grid_s']:>7.3f} {r['read_s']:>7.3f} {r['selected']:>9}")
    print(f"(medians of {args.repeats} ({args.exact_repeats} for exact), torch threads {torch.get_num_threads()}; query and remove exclude the "
          "PLY read, the text encoding and the grid decode (grid s: once per autoencoder, cached by the CLI))")
    if args.json:
        print(json.dumps(rows))


if __name__ == "__main__":
    main()
