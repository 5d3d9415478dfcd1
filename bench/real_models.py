"""extract-hcam's per-image cost with the real architectures at their real size: CLIP ViT-B/16 and SAM ViT-B.

No weights can be downloaded here, so both models are built from `transformers` config classes with random
weights (CLIP: openai/clip-vit-base-patch16's values, 149.6 M parameters; SAM ViT-B: 93.7 M, initializer_range
0.02 so that the weights are not near zero), saved like checkpoints and exported with `langsurf models export`
(once; the folders stay in --work). Each row then runs in a fresh process, so its peak RSS is its own: the
backends are built as extract-hcam builds them and extract-hcam's per-image work (`extract_image`: dense features,
masks, pooling) runs on --images photos; seconds are the median over the images, wall clock and CPU (the
machine is shared: CPU seconds are the steadier figure).

With random weights SAM's predicted IoU stays near 0 and no mask passes LangSplat's filters, so the staged
decoder skips all mask upscaling; the `filters off` rows (every mask kept, upscaled, scored and NMS'd) are the
worst case. --compare also runs today's one-call decoder (exported beside the folder) on one image with the
filters off and reports how well its masks match the staged decoder's (best IoU of each mask, per level).

    .venv/bin/python bench/real_models.py [--work DIR] [--images 2] [--sizes 320x240 640x480] [--compare] [--json]
    .venv/bin/python bench/real_models.py --phases   # where one image's seconds go

The last line with --json is a list of rows {"encoder", "masks", "width", "height", "filters",
"seconds_per_image", "peak_rss_gb"} (plus "cpu_seconds_per_image"), encoder/masks as clip/sam/palette/classic.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from langsurf.models.base import LEVELS  # noqa: E402
from tests.tiny_models import random_image, tiny_vocab  # noqa: E402

# (encoder, masks, filters) per size; filters apply to SAM only
ROWS = [("palette", "classic", "on"), ("clip", "classic", "on"), ("palette", "sam", "on"), ("clip", "sam", "on"),
        ("clip", "sam", "off")]


def save_clip(folder: Path) -> None:
    """A random CLIP ViT-B/16 checkpoint (openai/clip-vit-base-patch16's configuration; a small BPE vocabulary
    stands in for its tokenizer, which only text queries use)."""
    import torch
    import transformers

    vocab, merges = tiny_vocab()
    torch.manual_seed(0)
    config = transformers.CLIPConfig(
        text_config=dict(hidden_size=512, intermediate_size=2048, num_hidden_layers=12, num_attention_heads=8,
                         max_position_embeddings=77, bos_token_id=0, eos_token_id=1, pad_token_id=1),
        vision_config=dict(hidden_size=768, intermediate_size=3072, num_hidden_layers=12, num_attention_heads=12,
                           image_size=224, patch_size=16),
        projection_dim=512,
    )
    transformers.CLIPModel(config).eval().save_pretrained(folder)
    transformers.CLIPTokenizer(vocab=vocab, merges=merges).save_pretrained(folder)


def save_sam(folder: Path) -> None:
    """A random SAM ViT-B checkpoint (hidden 768, 12 layers, global attention at 2, 5, 8, 11: SamConfig's default)."""
    import torch
    import transformers

    torch.manual_seed(0)
    config = transformers.SamConfig(vision_config=dict(initializer_range=0.02), initializer_range=0.02)
    transformers.SamModel(config).eval().save_pretrained(folder)


def langsurf(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "langsurf.cli.main", *args], check=True, cwd=ROOT,
                   env={**os.environ, "PYTHONPATH": str(ROOT)})


def prepare(work: Path) -> None:
    """Checkpoints and exported folders in `work`, made once."""
    for kind, save in (("clip", save_clip), ("sam", save_sam)):
        checkpoint = work / f"{kind}_checkpoint"
        if not (checkpoint / "config.json").is_file():
            print(f"building a random {kind} checkpoint", file=sys.stderr)
            save(checkpoint)
        if not (work / kind / "config.json").is_file():
            print(f"langsurf models export {kind} (minutes)", file=sys.stderr)
            langsurf("models", "export", kind, "--from", str(checkpoint), "--out", str(work / kind), "--force", "--quiet")


def write_reference_decoder(work: Path) -> Path:
    """Today's decoder graph: transformers' one-call SamDecoder (every prompt copies the image embedding)."""
    path = work / "reference_decoder" / "decoder.onnx"
    if path.is_file():
        return path
    import torch
    import transformers

    from langsurf.models.export import SamDecoder, _to_onnx

    print("exporting the one-call reference decoder (minutes)", file=sys.stderr)
    path.parent.mkdir(parents=True, exist_ok=True)
    model = transformers.SamModel.from_pretrained(work / "sam_checkpoint").eval()
    embeddings, points = torch.randn(1, 256, 64, 64), torch.rand(3, 2) * 1024
    _to_onnx(SamDecoder(model), (embeddings, points), path, ["image_embeddings", "point_coords"],
             ["masks", "iou_predictions"], dynamic_shapes=({}, {0: torch.export.Dim("points", min=1, max=4096)}))
    return path


def _generators(work: Path, encoder: str, masks: str, filters: str, points_per_side: int | None):
    from langsurf.models.onnx_sam import AutoMaskOptions, OnnxSamMaskGenerator
    from langsurf.models.registry import make_encoder, make_mask_generator

    enc = make_encoder(f"onnx:{work / 'clip'}" if encoder == "clip" else "palette")
    if masks == "classic":
        return enc, make_mask_generator("classic")
    grid = {} if points_per_side is None else {"points_per_side": points_per_side}
    off = {} if filters == "on" else {"pred_iou_thresh": -np.inf, "stability_score_thresh": 0.0}
    options = AutoMaskOptions(**grid, **off)
    return enc, OnnxSamMaskGenerator(work / "sam", options)


def child_row(work: Path, row: dict) -> dict:
    """One row, in this (fresh) process: build the backends, run extract_image on the images."""
    from langsurf.stages.extract_hcam import extract_image

    encoder, masker = _generators(work, row["encoder"], row["masks"], row["filters"], row["points_per_side"])
    wall, cpu, segments = [], [], []
    for i in range(row["images"]):
        image = random_image(row["height"], row["width"], seed=i)
        t0, c0 = time.perf_counter(), time.process_time()
        _, features = extract_image(image, encoder, masker)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        segments.append(sum(len(features[level]) for level in LEVELS))
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e9  # Linux: kB
    return {**{k: row[k] for k in ("encoder", "masks", "width", "height", "filters", "points_per_side")},
            "seconds_per_image": round(float(np.median(wall)), 2), "peak_rss_gb": round(peak, 2),
            "cpu_seconds_per_image": round(float(np.median(cpu)), 2), "segments_per_image": float(np.mean(segments))}


def child_compare(work: Path, row: dict) -> dict:
    """Filters off, one image: the staged decoder's masks against today's one-call decoder's."""
    from langsurf.models.onnx_sam import PerPromptDecoder, automatic_masks
    from langsurf.models.onnx_session import open_session

    _, staged = _generators(work, "palette", "sam", "off", None)
    session = open_session(Path(row["reference"]), {"image_embeddings": 4, "point_coords": 2},
                           {"masks": 4, "iou_predictions": 2}, "sam")

    def decode(embeddings: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        masks, iou = session.run(["masks", "iou_predictions"], {"image_embeddings": embeddings, "point_coords": points})
        return masks, iou

    image = random_image(row["height"], row["width"], seed=0)
    args = (staged.input_size, staged._mean, staged._std, staged.auto_options)
    t0 = time.perf_counter()
    new = automatic_masks(image, staged._embed, staged, *args)
    t1 = time.perf_counter()
    old = automatic_masks(image, staged._embed, PerPromptDecoder(decode), *args)
    t2 = time.perf_counter()
    result = {"width": row["width"], "height": row["height"], "staged_seconds": round(t1 - t0, 1),
              "one_call_seconds": round(t2 - t1, 1)}
    for level in LEVELS:
        best = [max((float((a & b).sum() / max((a | b).sum(), 1)) for b in new[level]), default=0.0) for a in old[level]]
        result[level] = {"one_call": len(old[level]), "staged": len(new[level]),
                         "min_iou": round(min(best, default=1.0), 4), "mean_iou": round(float(np.mean(best)) if best else 1.0, 4)}
    return result


def child_phases(work: Path, row: dict) -> dict:
    """One image, CLIP + SAM: CPU and wall seconds per phase of extract_image (each stage's calls wrapped)."""
    from langsurf.models import onnx_sam
    from langsurf.stages import extract_hcam

    encoder, masker = _generators(work, "clip", "sam", row["filters"], row["points_per_side"])
    phases: dict[str, list[float]] = {}

    def timed(name: str, f):
        def run(*args, **kwargs):
            c0, t0 = time.process_time(), time.perf_counter()
            result = f(*args, **kwargs)
            cpu, wall, calls = phases.get(name, [0.0, 0.0, 0])
            phases[name] = [cpu + time.process_time() - c0, wall + time.perf_counter() - t0, calls + 1]
            return result
        return run

    for name, owner, attr in [("SAM encoder", masker, "_embed"), ("decoder context", masker, "context"),
                              ("decoder prompts", masker, "prompts"), ("decoder masks (upscaling)", masker, "masks"),
                              ("post: upsample logits", onnx_sam, "upsample_logits"),
                              ("post: stability", onnx_sam, "stability_score"), ("post: boxes", onnx_sam, "mask_boxes"),
                              ("post: NMS", onnx_sam, "box_nms"), ("CLIP dense features", encoder, "encode_image"),
                              ("pooling", extract_hcam, "pool_masks")]:
        setattr(owner, attr, timed(name, getattr(owner, attr)))
    image = random_image(row["height"], row["width"], seed=0)
    c0, t0 = time.process_time(), time.perf_counter()
    extract_hcam.extract_image(image, encoder, masker)
    phases["total"] = [time.process_time() - c0, time.perf_counter() - t0, 1]
    return {name: [round(cpu, 2), round(wall, 2), calls] for name, (cpu, wall, calls) in phases.items()}


def run_child(mode: str, work: Path, row: dict) -> dict:
    out = subprocess.run([sys.executable, __file__, "--work", str(work), f"--{mode}", json.dumps(row)],
                         capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    if out.returncode:
        raise SystemExit(f"{mode} {row} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, default=Path(os.environ.get("LANGSURF_CACHE", "/tmp")) / "real_models")
    parser.add_argument("--images", type=int, default=2, help="photos per row (the median is reported)")
    parser.add_argument("--sizes", nargs="+", default=["320x240", "640x480"])
    parser.add_argument("--rows", nargs="+", default=None, help="only these rows, as encoder+masks+filters (clip+sam+on)")
    parser.add_argument("--points-per-side", type=int, default=None, help="SAM's grid for the sam rows (default 32)")
    parser.add_argument("--compare", action="store_true", help="also match the masks against today's one-call decoder")
    parser.add_argument("--phases", action="store_true",
                        help="only CPU and wall seconds per phase of one CLIP + SAM image (first size, filters on)")
    parser.add_argument("--json", action="store_true")
    for mode in ("row", "match", "phase"):
        parser.add_argument(f"--{mode}", help=argparse.SUPPRESS)
    args = parser.parse_args()
    children = {"row": child_row, "match": child_compare, "phase": child_phases}
    for mode, child in children.items():
        if getattr(args, mode):
            print(json.dumps(child(args.work, json.loads(getattr(args, mode)))))
            return
    args.work.mkdir(parents=True, exist_ok=True)
    prepare(args.work)
    if args.phases:
        width, height = (int(v) for v in args.sizes[0].split("x"))
        spec = {"width": width, "height": height, "filters": "on", "points_per_side": args.points_per_side}
        print(f"one {width}x{height} image, CLIP + SAM, filters on: {'phase':26} {'cpu s':>7} {'wall s':>7} {'calls':>5}")
        for name, (cpu, wall, calls) in run_child("phase", args.work, spec).items():
            print(f"{'':44}{name:26} {cpu:7.2f} {wall:7.2f} {calls:5}")
        return
    wanted = [tuple(r.split("+")) for r in args.rows] if args.rows else ROWS
    rows = []
    print(f"{'encoder':8} {'masks':8} {'size':8} {'filters':7} {'s/image':>8} {'cpu s':>7} {'peak GB':>8} {'segments':>8}")
    for size in args.sizes:
        width, height = (int(v) for v in size.split("x"))
        for encoder, masks, filters in wanted:
            spec = {"encoder": encoder, "masks": masks, "filters": filters, "width": width, "height": height,
                    "images": args.images, "points_per_side": args.points_per_side if masks == "sam" else None}
            row = run_child("row", args.work, spec)
            rows.append(row)
            print(f"{encoder:8} {masks:8} {size:8} {filters:7} {row['seconds_per_image']:8.2f} "
                  f"{row['cpu_seconds_per_image']:7.2f} {row['peak_rss_gb']:8.2f} {row['segments_per_image']:8.1f}", flush=True)
    if args.compare:
        width, height = (int(v) for v in args.sizes[0].split("x"))
        match = run_child("match", args.work, {"width": width, "height": height,
                                               "reference": str(write_reference_decoder(args.work))})
        print(f"filters off, {width}x{height}: staged {match['staged_seconds']} s, one-call {match['one_call_seconds']} s")
        for level in LEVELS:
            m = match[level]
            print(f"  level {level}: {m['one_call']} masks one-call, {m['staged']} staged; best IoU of each "
                  f"one-call mask: min {m['min_iou']}, mean {m['mean_iou']}")
    if args.json:
        print(json.dumps(rows))


if __name__ == "__main__":
    main()
