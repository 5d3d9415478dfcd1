"""`langsurf run DATA`: the whole pipeline with up-to-date skipping, then DATA/report/index.html."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from langsurf.cli.common import DataArg, JsonOpt, QuietOpt, print_summary, progress_display
from langsurf.pipeline import RunConfig, read_options, run_pipeline


def run(
    data: DataArg = Path("."),
    text: Annotated[Optional[list[str]], typer.Option("--text", help="A query (repeatable). Default: on a `langsurf synth` scene its categories, else none.")] = None,
    config: Annotated[Optional[Path], typer.Option("--config", help="TOML file with one table per step of stage options, e.g. a table train-1 with iterations = 3000 (docs/guide.md).")] = None,
    force: Annotated[bool, typer.Option("--force", help="Redo every step even if it is up to date.")] = False,
    quiet: QuietOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """colmap -> extract-hcam -> fit-autoencoder -> train 1 -> render -> query -> export-mesh -> report.

    Each step that is up to date (same inputs and options) is skipped, so a rerun after a change redoes only what
    depends on it. Ctrl-C says which step stopped; the next run continues there.
    """
    options = read_options(config) if config is not None else {}
    with progress_display(quiet) as progress:
        result = run_pipeline(data, RunConfig(texts=text or None, options=options, force=force), progress)
    if not as_json:
        for s in result.steps:
            note = f"  ({s.summary['skipped']})" if s.status == "skipped" else ""
            print(f"  {s.name:<18} {s.status:<11} {s.seconds:8.1f} s{note}")
        if result.did_nothing:
            print("everything is up to date: nothing to do (--force redoes it all)")
    render = next((s.summary for s in result.steps if s.name == "render"), {})
    evaluation = next((s.summary for s in result.steps if s.name == "evaluate" and "markdown" in s.summary), None)
    if evaluation and not as_json:
        print(evaluation["markdown"])
    summary = {
        "test_psnr": render.get("psnr"), "test_ssim": render.get("ssim"), "report": result.report, "steps": len(result.steps), "done": sum(s.status == "done" for s in result.steps),
        "seconds": round(sum(s.seconds for s in result.steps), 2),
    }
    if as_json:
        summary["per_step"] = {s.name: {"status": s.status, "seconds": round(s.seconds, 2)} for s in result.steps}
        summary["render"] = render
        summary["evaluation"] = evaluation and {"rows": evaluation["rows"], "overall": evaluation["overall"]}
    print_summary("run", summary, as_json)
