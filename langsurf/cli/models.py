"""`langsurf models`: list the encoder and mask backends; `langsurf models export`: checkpoint -> ONNX folder."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from langsurf.cli.common import JsonOpt, QuietOpt, print_summary, progress_display
from langsurf.errors import LangsurfError

app = typer.Typer(
    help="Model backends: list them (the default), or export a transformers CLIP/SAM checkpoint to ONNX.",
    add_completion=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)


@app.callback(invoke_without_command=True)
def _default(ctx: typer.Context) -> None:
    """Model backends for --encoder and --masks. Bare `langsurf models` lists them."""
    if ctx.invoked_subcommand is None:
        list_backends(as_json=False)


@app.command("list")
def list_backends(as_json: JsonOpt = False) -> None:
    """List the --encoder and --masks backends with what each needs."""
    from langsurf.models.registry import BACKENDS

    if as_json:
        print_summary("", {"backends": [{"option": f"--{kind}", "spec": spec, "description": text}
                                        for kind, spec, text in BACKENDS]}, as_json=True)
        return
    width = max(len(f"--{kind} {spec}") for kind, spec, _ in BACKENDS)
    print("model backends (docs/models.md: how to get the real CLIP and SAM models)")
    for kind, spec, text in BACKENDS:
        print(f"  {f'--{kind} {spec}':<{width}}  {text}")


def _input_size(value: str | None) -> tuple[int, int] | None:
    if value is None:
        return None
    parts = value.lower().split("x")
    try:
        sizes = [int(p) for p in parts]
    except ValueError:
        sizes = []
    if len(sizes) not in (1, 2) or min(sizes) <= 0:
        raise LangsurfError(f"--input-size {value!r}: give one size (224) or HEIGHTxWIDTH (336x448)")
    return (sizes[0], sizes[-1])


def _size(size: int) -> str:
    return f"{size / 1e6:.1f} MB" if size >= 1e6 else f"{size / 1e3:.1f} kB"


@app.command("export")
def export(
    kind: Annotated[str, typer.Argument(help="clip (dense encoder) or sam (mask generator).")],
    source: Annotated[str, typer.Option("--from", help="A transformers checkpoint: a local folder (save_pretrained) or a hub id such as openai/clip-vit-base-patch16 or facebook/sam-vit-base (needs internet).")],
    out: Annotated[Path, typer.Option("--out", help="Folder to write (.onnx graphs, tokenizer, config.json); use it as --encoder onnx:OUT or --masks onnx:OUT.")],
    input_size: Annotated[str | None, typer.Option("--input-size", help="clip only: the vision input, HEIGHTxWIDTH or one size, multiples of the patch size; sets the dense grid (default: the model's own, 224 -> 14x14 for ViT-B/16).")] = None,
    quantize: Annotated[bool, typer.Option("--quantize", help="sam only: the image encoder's weights in int8 (measured 1.3-1.6x faster, 112 MB, ~5% relative error in the embeddings; the decoder stays float: quantised, it agreed on only 69% of mask signs).")] = False,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing --out folder.")] = False,
    as_json: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Turn a transformers CLIP or SAM checkpoint into the ONNX folder the onnx: backends read."""
    from langsurf.models.export import export_clip, export_sam

    if kind not in ("clip", "sam"):
        raise LangsurfError(f"models export {kind!r}: choose clip or sam")
    if kind == "sam" and input_size is not None:
        raise LangsurfError("--input-size applies to clip only (SAM's input size is fixed by the model)")
    if kind == "clip" and quantize:
        raise LangsurfError("--quantize applies to sam only (its image encoder)")
    with progress_display(quiet) as progress:
        if kind == "clip":
            result = export_clip(source, out, _input_size(input_size), force, progress)
        else:
            result = export_sam(source, out, force, quantize, progress)
    option = "--encoder" if kind == "clip" else "--masks"
    summary = {"out": result.out, **{f"file {name}": _size(size) for name, size in result.files.items()},
               **{f"onnx vs torch {name}": f"{error:.1e}" for name, error in result.check.items()},
               "seconds": round(result.seconds, 1), "use with": f"{option} onnx:{result.out}"}
    print_summary(f"exported {kind} from {source}", summary, as_json)
