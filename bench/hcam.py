"""Benchmark and acceptance figures of `extract-hcam` + `fit-autoencoder` on synthetic scenes.

For each seed: generate a scene (langsurf.synth, `--preset hard` by default: strong sun with cast shadows, dark
room, patterned and glossy objects, black and white ones; `--preset easy` is the soft-light look), import its true poses (the colmap stage), extract hcam.h5,
fit the autoencoder, then report
- speed: seconds per image of extract-hcam (median and min over images; the machine is shared, min is the
  least disturbed), and of each part (encoder, masks, pooling) timed again on a few images, best of 3;
- 2D mIoU: per category, relevancy of the pooled features to the colour word painted into each level's
  segment map, LangSplat's protocol (smooth, best level, min-max normalise, threshold 0.4) against the
  ground-truth category masks, before any 3D training;
- masks: for each visible ground-truth object, the best IoU of any mask of a level (s, m, l), and the share
  of objects at >= 0.7;
- autoencoder: held-out reconstruction cosine.

    .venv/bin/python bench/hcam.py [--seeds 0 1 ... 7] [--preset hard|easy] [--views 24] [--work DIR] [--encoder palette] [--masks classic] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from langsurf.formats import hcam as hcam_format
from langsurf.models import relevancy as rel
from langsurf.models.base import LEVELS
from langsurf.models.registry import make_encoder, make_mask_generator
from langsurf.stages.colmap import ColmapConfig, run_colmap
from langsurf.scene_folder import read_image
from langsurf.stages.extract_hcam import ExtractHcamConfig, extract_image, pool_masks, run_extract_hcam, upsample
from langsurf.stages.fit_autoencoder import FitAutoencoderConfig, run_fit_autoencoder
from langsurf.synth import PRESETS, generate, preset_config

MIN_OBJECT_PX = 100  # objects smaller than this in a view are not scored for mask coverage


def evaluate(data: Path, encoder_spec: str) -> dict:
    scene_json = json.loads((data / "gt" / "scene.json").read_text())
    categories = scene_json["categories"]
    hcam = hcam_format.read(data / "hcam.h5")
    encoder = make_encoder(encoder_spec)
    negatives = rel.negative_embeddings(encoder)
    queries = {c: encoder.encode_text(c) for c in categories}
    ious: dict[str, list[float]] = {c: [] for c in categories}
    chosen: dict[str, int] = {level: 0 for level in LEVELS}
    coverage: dict[str, list[float]] = {level: [] for level in LEVELS}
    for img in hcam.images:
        stem = Path(img.name).stem
        category = np.load(data / "gt" / "category" / f"{stem}.npy")
        instance = np.load(data / "gt" / "instance" / f"{stem}.npy")
        if category.shape != (img.height, img.width):
            raise SystemExit(f"{img.name}: maps are {img.width}x{img.height}, ground truth {category.shape[::-1]}; rerun with full-size maps")
        for k, name in enumerate(categories):
            gt = category == k
            if not gt.any():
                continue
            maps = rel.level_maps(img.seg, img.features, queries[name], negatives)
            pred, level = rel.predict_mask(maps, rel.SMOOTH_SIZE)
            ious[name].append(rel.iou(pred, gt))
            chosen[level] += 1
        for i in np.unique(instance[instance >= 0]):
            obj = instance == i
            if obj.sum() < MIN_OBJECT_PX:
                continue
            for lv in LEVELS:
                seg = img.seg[lv]
                coverage[lv].append(max([rel.iou(seg == j, obj) for j in np.unique(seg[obj]) if j >= 0] + [0.0]))
    return {
        "miou": float(np.mean([v for vals in ious.values() for v in vals])),
        "miou_per_category": {c: float(np.mean(v)) for c, v in ious.items() if v},
        "views_per_category": {c: len(v) for c, v in ious.items() if v},
        "level_chosen": chosen,
        "masks": {
            lv: {"mean_best_iou": float(np.mean(v)), "min_best_iou": float(np.min(v)), "share_ge_0.7": float(np.mean(np.array(v) >= 0.7)),
                 "objects": len(v), "segments_per_image": float(np.mean([len(img.features[lv]) for img in hcam.images]))}
            for lv, v in coverage.items()
        },
    }


def part_timings(data: Path, encoder_spec: str, masks_spec: str, max_image_size: int, images: int = 4) -> dict[str, float]:
    """Best-of-3 seconds of each part of extract_image on the first few images (median over images)."""
    encoder, masker = make_encoder(encoder_spec), make_mask_generator(masks_spec)
    paths = sorted((data / "images").glob("*.png"))[:images]
    parts: dict[str, list[float]] = {"load": [], "encoder": [], "masks": [], "pooling": [], "total": []}
    for path in paths:
        best: dict[str, float] = {k: float("inf") for k in parts}
        for _ in range(3):
            t0 = time.perf_counter()
            img = read_image(path, max_image_size)
            t1 = time.perf_counter()
            dense = upsample(encoder.encode_image(img), *img.shape[:2])
            t2 = time.perf_counter()
            masks = masker.generate(img)
            t3 = time.perf_counter()
            for lv in LEVELS:
                pool_masks(dense, masks[lv])
            t4 = time.perf_counter()
            extract_image(img, encoder, masker)
            t5 = time.perf_counter()
            for k, v in zip(parts, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4 + t1 - t0)):
                best[k] = min(best[k], v)
        for k in parts:
            parts[k].append(best[k])
    return {k: float(np.median(v)) for k, v in parts.items()}


def run_seed(seed: int, preset: str, views: int, work: Path, encoder: str, masks: str, max_image_size: int, timing_images: int, autoencoder: bool) -> dict:
    data = work / f"{preset}_seed{seed}_views{views}"
    if not (data / "gt" / "scene.json").is_file():
        generate(data, preset_config(preset, seed=seed, views=views))
    run_colmap(data, ColmapConfig(source="colmap"))
    t0 = time.perf_counter()
    ex = run_extract_hcam(data, ExtractHcamConfig(encoder=encoder, masks=masks, max_image_size=max_image_size, force=True))
    extract_seconds = time.perf_counter() - t0
    out = {
        "seed": seed, "images": ex.images, "size": f"{ex.width}x{ex.height}",
        "extract_seconds": extract_seconds, "extract_seconds_per_image_median": ex.seconds_per_image,
        "parts_best_of_3": part_timings(data, encoder, masks, max_image_size, timing_images) if timing_images else None,
    }
    if autoencoder:
        ae = run_fit_autoencoder(data, FitAutoencoderConfig(force=True))
        out.update({
            "autoencoder_heldout_cosine": ae.heldout_cosine, "autoencoder_heldout_cosine_min": ae.heldout_cosine_min,
            "autoencoder_segments": ae.segments, "autoencoder_epochs": ae.epochs, "autoencoder_seconds": ae.seconds,
        })
    out.update(evaluate(data, encoder))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--preset", choices=list(PRESETS), default="hard", help="light and materials of the scenes (langsurf synth --preset)")
    ap.add_argument("--views", type=int, default=24)
    ap.add_argument("--work", type=Path, default=None, help="folder for the scenes (kept; default: a temporary folder)")
    ap.add_argument("--encoder", default="palette")
    ap.add_argument("--masks", default="classic")
    ap.add_argument("--max-image-size", type=int, default=640)
    ap.add_argument("--timing-images", type=int, default=4, help="images timed part by part, best of 3 (0: none)")
    ap.add_argument("--no-autoencoder", action="store_true", help="skip fit-autoencoder (mIoU and masks need only hcam.h5)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        rows = [run_seed(s, args.preset, args.views, work, args.encoder, args.masks, args.max_image_size, args.timing_images, not args.no_autoencoder) for s in args.seeds]
    if args.json:
        print(json.dumps(rows))
        return
    for r in rows:
        p = r["parts_best_of_3"]
        print(f"seed {r['seed']} ({args.preset}): {r['images']} images {r['size']}, encoder {args.encoder}, masks {args.masks}")
        print(f"  extract-hcam   {r['extract_seconds']:.1f} s total, {r['extract_seconds_per_image_median']:.3f} s/image (median, loaded machine)")
        if p:
            print(f"  parts (best of 3, median of {args.timing_images} images): total {p['total']:.3f} s = load {p['load']:.3f} + encoder {p['encoder']:.3f} + masks {p['masks']:.3f} + pooling {p['pooling']:.3f}")
        print(f"  2D mIoU        {r['miou']:.3f}  " + "  ".join(f"{c} {v:.3f}" for c, v in r["miou_per_category"].items()))
        print(f"  level chosen   {r['level_chosen']}")
        for lv, m in r["masks"].items():
            print(f"  masks {lv}        best IoU mean {m['mean_best_iou']:.3f} min {m['min_best_iou']:.3f}, >= 0.7: {100 * m['share_ge_0.7']:.1f}% of {m['objects']} objects, {m['segments_per_image']:.1f} segments/image")
        if "autoencoder_seconds" in r:
            print(f"  autoencoder    held-out cosine {r['autoencoder_heldout_cosine']:.4f} (min {r['autoencoder_heldout_cosine_min']:.4f}), {r['autoencoder_segments']} segments, {r['autoencoder_epochs']} epochs, {r['autoencoder_seconds']:.1f} s")
    if len(rows) > 1:
        print(f"all {len(rows)} seeds ({args.preset}): 2D mIoU per colour word, mean over every view that shows it")
        words = sorted({c for r in rows for c in r["miou_per_category"]})
        for c in words:
            n = sum(r["views_per_category"].get(c, 0) for r in rows)
            mean = sum(r["miou_per_category"].get(c, 0.0) * r["views_per_category"].get(c, 0) for r in rows) / n
            print(f"  {c:8s} {mean:.3f}  ({n} views)")
        for lv in LEVELS:
            print(f"  masks {lv}  best IoU mean {np.mean([r['masks'][lv]['mean_best_iou'] for r in rows]):.3f}, >= 0.7: {100 * np.mean([r['masks'][lv]['share_ge_0.7'] for r in rows]):.1f}% (mean over seeds)")
        print(f"  extract-hcam {np.median([r['extract_seconds_per_image_median'] for r in rows]):.3f} s/image (median over seeds)")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
