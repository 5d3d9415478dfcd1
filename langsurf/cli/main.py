"""Entry point of the `langsurf` command."""

from __future__ import annotations

import sys

import typer

from langsurf import __version__
from langsurf.errors import Interrupted, LangsurfError
from langsurf.runtime import keep_freed_memory

app = typer.Typer(
    name="langsurf",
    help="LangSurf: photos -> Gaussians with language features on object surfaces -> text queries in 2D and 3D.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_show_locals=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)


def _version(value: bool) -> None:
    if value:
        print(f"langsurf {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version and exit."),
) -> None:
    """LangSurf toolchain. Each subcommand is one stage; they exchange HDF5 and PLY artifacts in the scene folder."""


# Commands, in pipeline order. Each module defines one function per command.
from langsurf.cli import colmap, export_mesh, extract_hcam, fit_autoencoder, info, models, query, render, run, synth, train  # noqa: E402

app.command("synth")(synth.synth)
app.command("colmap")(colmap.colmap)
app.command("extract-hcam")(extract_hcam.extract_hcam)
app.command("fit-autoencoder")(fit_autoencoder.fit_autoencoder)
app.command("train")(train.train)
app.command("render")(render.render)
app.command("query")(query.query)
app.command("export-mesh")(export_mesh.export_mesh)
app.command("run")(run.run)
app.add_typer(models.app, name="models")
app.command("info")(info.info)


def main() -> None:
    """Run the CLI: bad input is one line on stderr and exit code 2, Ctrl-C says what was kept (exit 130); a bug
    keeps its traceback (exit 1)."""
    keep_freed_memory()
    try:
        app(standalone_mode=True)
    except LangsurfError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    except Interrupted as e:  # typer turns a bare KeyboardInterrupt into a silent exit 130: stages raise this
        print(f"interrupted: {e}", file=sys.stderr)
        sys.exit(130)


if __name__ == "__main__":
    main()
