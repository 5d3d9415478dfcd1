"""`langsurf extract-hcam DATA`: context-aware features pooled over s/m/l masks, per image -> hcam.h5."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from langsurf.cli.common import DataArg, ForceOpt, JsonOpt, QuietOpt, print_summary, progress_display
from langsurf.stages.extract_hcam import ExtractHcamConfig, run_extract_hcam

_D = ExtractHcamConfig()


def extract_hcam(
    data: DataArg = Path("."),
    encoder: Annotated[str, typer.Option(help="Dense feature encoder: palette (built in, colour words only), onnx:DIR or transformers:DIR_OR_ID. See `langsurf models`.")] = _D.encoder,
    masks: Annotated[str, typer.Option(help="Mask generator: classic (built in), onnx:DIR (SAM) or transformers:DIR_OR_ID. See `langsurf models`.")] = _D.masks,
    max_image_size: Annotated[int, typer.Option(help="Longest side, in px, of the images the features and masks are computed on (0: full size); the maps in hcam.h5 have this size. Not the SfM size of `colmap --max-image-size`.")] = _D.max_image_size,
    points_per_side: Annotated[int | None, typer.Option(help="SAM masks only: prompt grid of N x N points (default 32, LangSplat's). 16 decodes 4x fewer prompts: SAM ViT-B on a CPU about 1.8x faster per image, coarser masks (docs/models.md).")] = None,
    pooling: Annotated[str, typer.Option(help="hcam: pool the whole image's dense features over each mask (the paper's HCAM); crop: LangSplat's per-mask crops, background blanked, each encoded alone (the paper's 'w/o HCAM' ablation).")] = _D.pooling,
    preview: Annotated[bool, typer.Option("--preview", help="Also write DATA/hcam_preview/<image>.png: s/m/l segments (top) and a PCA colouring of their features (bottom).")] = False,
    force: ForceOpt = False,
    quiet: QuietOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Hierarchical-Context Awareness Module: per image, dense features of the whole image averaged over every
    s/m/l mask (paper eq. 3), written to DATA/hcam.h5. Resumable: an interrupted run keeps the images done."""
    config = ExtractHcamConfig(encoder=encoder, masks=masks, max_image_size=max_image_size,
                               points_per_side=points_per_side, pooling=pooling, preview=preview, force=force)
    with progress_display(quiet) as progress:
        result = run_extract_hcam(data, config, progress)
    if result.no_segment:
        names = ", ".join(result.no_segment[:5]) + (", ..." if len(result.no_segment) > 5 else "")
        typer.echo(f"warning: {len(result.no_segment)} of {result.images} images have no segment from --masks "
                   f"{masks} ({names}): their features are empty", err=True)
    summary = {
        "hcam": result.path,
        "up_to_date": result.up_to_date,
        "images": result.images,
        "computed": result.computed,
        "reused": result.reused,
        "encoder": result.encoder,
        "masks": result.masks,
        "feature_dim": result.dim,
        "map_size": f"{result.width}x{result.height}",
        **{f"segments_{level}": round(n, 1) for level, n in result.segments.items()},
        "seconds": round(result.seconds, 2),
        "seconds_per_image": round(result.seconds_per_image, 3),
    }
    if result.preview_dir is not None:
        summary["preview"] = result.preview_dir
    print_summary("extract-hcam", summary, as_json)
