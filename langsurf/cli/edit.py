"""`langsurf remove` / `extract` / `insert`: cut a queried object out, keep only it, or place one in a scene."""

# No `from __future__ import annotations`: typer must see _edit_command's --out help, a closure variable.
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Optional

import typer

from langsurf.cli.common import BackendOpt, DataArg, JsonOpt, Level, ViewsOpt, print_summary
from langsurf.cli.query import AutoencoderOpt, InstanceOpt, LevelOpt, PlyOpt
from langsurf.errors import LangsurfError
from langsurf.field import field_ply
from langsurf.query3d import DEFAULT_THRESHOLD
from langsurf.stages.edit import EditConfig, EditPaths, InsertConfig, run_edit, run_insert

TextOpt = Annotated[str, typer.Option("--text", help='The object, e.g. "red" (the built-in palette encoder knows colour words only).')]
EditThresholdOpt = Annotated[float, typer.Option("--threshold", help="On the raw relevancy (as query --out).")]


def _edit_command(keep_inside: bool, out_default: str, out_help: str, doc: str) -> Callable[..., None]:
    """The remove (keep_inside False) or extract command: the same options, a different --out."""

    def command(
        data: DataArg = Path("."),
        text: TextOpt = "",
        out: Annotated[Path, typer.Option("--out", help=out_help)] = Path(out_default),
        instance: InstanceOpt = None,
        ply: PlyOpt = None,
        autoencoder: AutoencoderOpt = None,
        level: LevelOpt = Level.auto,
        threshold: EditThresholdOpt = DEFAULT_THRESHOLD,
        render: Annotated[Optional[Path], typer.Option("--render", help="Folder for <view>_before_after.png: each view rendered before (left) and after (right).")] = None,
        views: ViewsOpt = "test",
        backend: BackendOpt = "auto",
        as_json: JsonOpt = False,
    ) -> None:
        config = EditConfig(text, keep_inside, level.value, threshold, instance, views, backend)
        result = run_edit(EditPaths(data, out, ply, autoencoder, render), config)
        summary = {
            "text": text, "gaussians_ply": result.ply, "level": result.level, "selected": result.selected, "inside_hull": result.inside,
            "written": result.written, "of": result.gaussians, "out": result.out or "none", "renders": len(result.renders),
            "seconds": round(result.seconds, 3),
        }
        if result.instance_sizes is not None:
            summary.update(instance=result.instance, instance_sizes=result.instance_sizes)
        print_summary("extract" if keep_inside else "remove", summary, as_json)
        if result.out is None:
            typer.echo(f"note: no Gaussian is more relevant to {text!r} than the threshold {threshold}; nothing written", err=True)

    command.__doc__ = doc
    return command


remove = _edit_command(False, "removed.ply", "The scene without the object: a 3DGS PLY, language and instance properties kept.",
                       "Delete every Gaussian inside the convex hull of those answering --text (the paper's removal).")
extract = _edit_command(True, "object.ply", "The object alone: a 3DGS PLY (for `langsurf insert`).",
                        "Keep only the Gaussians inside the convex hull of those answering --text.")


def _triple(value: str, option: str) -> tuple[float, float, float]:
    try:
        x, y, z = (float(v) for v in value.split(","))
    except ValueError:
        raise LangsurfError(f"{option} {value!r}: give three comma-separated numbers, e.g. {option} 0.5,0,0") from None
    return x, y, z


def insert(
    data: DataArg = Path("."),
    object_ply: Annotated[Path, typer.Option("--object", help="Gaussians to insert (e.g. from `langsurf extract`).")] = Path("object.ply"),
    out: Annotated[Path, typer.Option("--out", help="The scene with the object: a 3DGS PLY.")] = Path("inserted.ply"),
    ply: PlyOpt = None,
    translate: Annotated[str, typer.Option("--translate", help="x,y,z: where the object's centre moves by, in scene units.")] = "0,0,0",
    rotate: Annotated[str, typer.Option("--rotate", help="rx,ry,rz degrees about the object's centre (x, then y, then z, world axes).")] = "0,0,0",
    scale: Annotated[float, typer.Option("--scale", help="Uniform scale about the object's centre.")] = 1.0,
    as_json: JsonOpt = False,
) -> None:
    """Place the Gaussians of --object in the scene (the paper's adding), rotating covariances and SH colours."""
    config = InsertConfig(_triple(translate, "--translate"), _triple(rotate, "--rotate"), scale)
    r = run_insert(field_ply(data, ply, stages=(3, 2, 1)), object_ply, out, config)
    print_summary("insert", {"out": r.out, "scene_gaussians": r.scene, "inserted": r.inserted, "centre": r.centre,
                             "dropped_features": ", ".join(r.dropped_features) or "none"}, as_json)

