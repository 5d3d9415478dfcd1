"""`langsurf evaluate [DATA]`: the paper's 2D (LERF-OVS) and 3D (ScanNet) protocols as one table."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from langsurf.cli.common import DataArg, JsonOpt, SceneOpt, print_summary
from langsurf.cli.query import AutoencoderOpt, PlyOpt, SourceOpt
from langsurf.stages.evaluate import EvaluateConfig, EvaluatePaths, run_evaluate

_D = EvaluateConfig()


def evaluate(
    data: DataArg = Path("."),
    points: Annotated[Optional[Path], typer.Option("--points", help="3D: labelled point cloud PLY (x y z and an integer label), e.g. synth's gt/points.ply.")] = None,
    categories: Annotated[Optional[Path], typer.Option("--categories", help="3D: label names: JSON list, {\"categories\": [...]} (synth's gt/scene.json) or ScanNet's label TSV.")] = None,
    labels: Annotated[Optional[Path], typer.Option("--labels", help="2D: folder of LERF-OVS label JSON per view (synth's gt/labels).")] = None,
    tau: Annotated[float, typer.Option("--tau", help="3D: F-score distance in world units, the frame of the PLY and the labelled points (DESIGN.md: 0.05).")] = _D.tau,
    threshold: Annotated[float, typer.Option("--threshold", help="3D: selection threshold on the raw relevancy (as query --out).")] = _D.threshold,
    ply: PlyOpt = None,
    autoencoder: AutoencoderOpt = None,
    scene: SceneOpt = None,
    source: SourceOpt = _D.source,
    hcam: Annotated[Optional[Path], typer.Option("--hcam", help="2D with --source hcam: hcam.h5 whose segment features give the relevancy maps (default DATA/hcam.h5).")] = None,
    csv_out: Annotated[Optional[Path], typer.Option("--csv", help="Also write the table as CSV.")] = None,
    as_json: JsonOpt = False,
) -> None:
    """Score the queries of the labels: 3D precision, recall, F-score at tau and floater share of the selected
    Gaussians; 2D mIoU and localisation accuracy. A markdown table per query and overall."""
    paths = EvaluatePaths(data, points, categories, labels, scene, hcam, ply, autoencoder, csv_out)
    result = run_evaluate(paths, EvaluateConfig(tau=tau, threshold=threshold, source=source))
    if as_json:
        print_summary("evaluate", {"rows": result.rows, "overall": result.overall}, True)
    else:
        print(result.markdown())
