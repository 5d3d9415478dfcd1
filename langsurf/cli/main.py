"""Entry point of the `langsurf` command."""

from __future__ import annotations

import json
import sys

import typer

from langsurf import __version__
from langsurf.errors import Interrupted, LangsurfError
from langsurf.runtime import keep_freed_memory

app = typer.Typer(
    name="langsurf",
    help="LangSurf: photos -> Gaussians with language features on object surfaces -> text queries in 2D and 3D.",
    no_args_is_help=True,
    add_completion=True,  # --install-completion / --show-completion for bash, zsh, fish, PowerShell
    rich_markup_mode=None,  # click's plain help: flags shown as flags, choices listed (typer's rich help shows <bool>)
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
from langsurf.cli import colmap, edit, evaluate, export_mesh, extract_hcam, fit_autoencoder, info, models, query, render, run, synth, train  # noqa: E402

app.command("synth")(synth.synth)
app.command("colmap")(colmap.colmap)
app.command("extract-hcam")(extract_hcam.extract_hcam)
app.command("fit-autoencoder")(fit_autoencoder.fit_autoencoder)
app.command("train")(train.train)
app.command("render")(render.render)
app.command("query")(query.query)
app.command("remove")(edit.remove)
app.command("extract")(edit.extract)
app.command("insert")(edit.insert)
app.command("evaluate")(evaluate.evaluate)
app.command("export-mesh")(export_mesh.export_mesh)
app.command("run")(run.run)
app.add_typer(models.app, name="models")
app.command("info")(info.info)


def main() -> None:
    """Run the CLI: bad input (a LangsurfError, or an option click refuses) is one line on stderr and exit code 2,
    Ctrl-C says what was kept (exit 130); a bug keeps its traceback (exit 1). With --json the failure is also one
    JSON object, {"error": ..., "exit_code": ...}, as the last line of stdout, so scripts parse every outcome."""
    keep_freed_memory()
    as_json = "--json" in sys.argv[1:]
    try:
        code = app(standalone_mode=False)
    except typer.TyperException as e:  # an option or argument click refuses: its usage message
        message = " ".join(e.format_message().split())  # one line, as every other bad input
        print(f"error: {message}; see `langsurf {' '.join(a for a in sys.argv[1:2] if not a.startswith('-'))} --help`".replace("  ", " "), file=sys.stderr)
        _fail(message, e.exit_code, as_json)
    except LangsurfError as e:
        print(f"error: {e}", file=sys.stderr)
        _fail(str(e), 2, as_json)
    except (Interrupted, typer.Abort) as e:  # stages raise Interrupted on Ctrl-C; click's Abort elsewhere
        print(f"interrupted: {e}" if str(e) else "interrupted", file=sys.stderr)
        _fail(f"interrupted: {e}" if str(e) else "interrupted", 130, as_json)
    sys.exit(code if isinstance(code, int) else 0)


def _fail(message: str, code: int, as_json: bool) -> None:
    if as_json:
        print(json.dumps({"error": message, "exit_code": code}), flush=True)
    sys.exit(code)


if __name__ == "__main__":
    main()
