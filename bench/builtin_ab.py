"""In-process A/B of the built-in backends (palette encoder, classic masks) of this checkout against another's.

The other checkout's `langsurf/models/palette.py` and `classic_masks.py` are loaded under other module names,
and each image is run through the four cases in turn, rounds interleaved, so that a shared machine's drift
cancels; the table gives the best of the rounds per image, median and max over images.

    git worktree add /tmp/before 33f0f74
    .venv/bin/python bench/builtin_ab.py --before /tmp/before [--views 4] [--rounds 3] [--json]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import time
from pathlib import Path
from types import ModuleType

import numpy as np

from langsurf.models.classic_masks import ClassicMaskGenerator
from langsurf.models.palette import PaletteEncoder
from langsurf.synth import preset_config
from langsurf.synth.layout import make_layout
from langsurf.synth.render import Renderer


def load(path: Path, name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def images(views: int) -> list[np.ndarray]:
    """`views` views of hard seed 0 and of easy seed 0, 320x240."""
    out = []
    for preset in ("hard", "easy"):
        layout = make_layout(preset_config(preset, seed=0, views=views))
        renderer = Renderer(layout)
        out += [renderer.render(R, t).color for R, t in layout.poses]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--before", type=Path, required=True, help="the other checkout (its root folder)")
    ap.add_argument("--views", type=int, default=4, help="views per preset")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    models = args.before / "langsurf" / "models"
    old_palette, old_masks = load(models / "palette.py", "before_palette"), load(models / "classic_masks.py", "before_classic_masks")
    cases = {
        "encoder before": old_palette.PaletteEncoder().encode_image, "encoder this": PaletteEncoder().encode_image,
        "masks before": old_masks.ClassicMaskGenerator().generate, "masks this": ClassicMaskGenerator().generate,
    }
    imgs = images(args.views)
    best = {k: [np.inf] * len(imgs) for k in cases}
    for _ in range(args.rounds):
        for i, img in enumerate(imgs):
            for k, fn in cases.items():
                t = time.perf_counter()
                fn(img)
                best[k][i] = min(best[k][i], time.perf_counter() - t)
    rows = {k: {"median_s": float(np.median(v)), "max_s": float(np.max(v))} for k, v in best.items()}
    for who in ("before", "this"):
        rows[f"total {who}"] = {s: rows[f"encoder {who}"][s] + rows[f"masks {who}"][s] for s in ("median_s", "max_s")}
    if args.json:
        print(json.dumps(rows))
        return
    print(f"{len(imgs)} images 320x240 (hard and easy seed 0), best of {args.rounds} interleaved rounds, seconds per image")
    for k, r in rows.items():
        print(f"  {k:16s} median {r['median_s']:.3f}  max {r['max_s']:.3f}")


if __name__ == "__main__":
    main()
