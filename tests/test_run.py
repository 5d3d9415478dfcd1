"""`langsurf run`: the steps in order on a small synthetic scene, the report page and its images, a second run that
does nothing, Ctrl-C naming the step and continuing there, bad input; the full-size acceptance run (slow)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from html.parser import HTMLParser
from pathlib import Path

import pytest

from langsurf import pipeline, report
from langsurf.errors import Interrupted, LangsurfError
from langsurf.synth import SynthConfig, generate

LANGSURF = [sys.executable, "-c", "from langsurf.cli.main import main; main()"]
FAST = {"fit-autoencoder": {"epochs": 2}, "train-1": {"iterations": 40}, "train-2": {"iterations": 20}, "train-3": {"iterations": 10}}


class _Images(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.sources: list[str] = []
        self.remote: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        for name, value in attrs:
            if name in ("src", "href") and value:
                (self.remote if "://" in value or value.startswith("//") else self.sources).append(value)


def check_report(index: Path) -> list[str]:
    """The images the page shows; fails if one is missing or anything is fetched from elsewhere."""
    parser = _Images()
    parser.feed(index.read_text())
    assert parser.remote == []
    missing = [src for src in parser.sources if not (index.parent / src).is_file()]
    assert missing == []
    return parser.sources


@pytest.fixture(scope="module")
def ran(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, pipeline.RunResult]:
    data = tmp_path_factory.mktemp("run") / "scene"
    generate(data, SynthConfig(views=9, width=64, height=48, objects=2, supersample=1))
    return data, pipeline.run_pipeline(data, pipeline.RunConfig(options=FAST))


def test_every_step_runs_and_the_report_shows_them(ran: tuple[Path, pipeline.RunResult]) -> None:
    data, result = ran
    assert [s.name for s in result.steps] == [name for name, _ in pipeline.STEPS]
    assert [s.status for s in result.steps] == ["done"] * len(pipeline.STEPS)
    assert all((data / f"stage{n}.ply").is_file() for n in (1, 2, 3)) and (data / "mesh.ply").is_file()
    sources = check_report(result.report)
    page = result.report.read_text()
    categories = json.loads((data / "gt/scene.json").read_text())["categories"]
    for text in categories:  # the synth scene's categories are queried by default, one overlay per test view
        assert any(src.startswith(f"query/{text}/") and src.endswith("_overlay.png") for src in sources)
    assert "mesh.png" in sources and any(src.endswith("_compare.png") for src in sources)
    answers = {s.name: s.summary for s in result.steps}["query 3D / remove"]["texts"]
    assert set(answers) == set(categories)
    found = {t for t, a in answers.items() if a["selected"]}  # this tiny scene's 20 stage-2 iterations may select nothing
    for kind in ("extracted", "removed"):  # the 3D answer and the scene after remove, for every query that selected some
        assert {src.split("/")[1] for src in sources if src.startswith("query/") and f"/{kind}/" in src} == found
    assert {t for t in categories if (data / "query" / f"{t}.ply").is_file()} == found
    assert "<h2>Evaluation" in page and all(f"<td>{t}</td>" in page for t in categories)
    assert all(name in page for name, _ in pipeline.STEPS[:-1])  # the time of each step


def test_second_run_does_nothing(ran: tuple[Path, pipeline.RunResult]) -> None:
    data, _ = ran
    start = time.perf_counter()
    r = subprocess.run([*LANGSURF, "run", str(data), "--json", "--quiet", "--config", str(_toml(data.parent / "fast.toml"))], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout.splitlines()[-1])
    assert summary["done"] == 0 and time.perf_counter() - start < 30
    assert {v["status"] for v in summary["per_step"].values()} == {"up to date"}  # the synth scene has every input


def _toml(path: Path) -> Path:
    path.write_text("".join(f"[{step}]\n" + "".join(f"{k} = {v}\n" for k, v in opts.items()) for step, opts in FAST.items()))
    return path


def test_interrupt_names_the_step_and_the_next_run_continues(ran: tuple[Path, pipeline.RunResult], monkeypatch: pytest.MonkeyPatch) -> None:
    data, _ = ran
    (data / "mesh.ply").unlink()
    (data / "run.json").write_text("{}")  # forget the keyed steps: render, query, export-mesh, report run again

    def stop(c: object) -> None:
        raise KeyboardInterrupt

    steps = dict(pipeline.STEPS)
    monkeypatch.setattr(pipeline, "STEPS", [(n, stop if n == "export-mesh" else f) for n, f in pipeline.STEPS])
    with pytest.raises(Interrupted, match=r"stopped in step export-mesh; run `langsurf run .*` again to continue there"):
        pipeline.run_pipeline(data, pipeline.RunConfig(options=FAST))
    monkeypatch.setattr(pipeline, "STEPS", list(steps.items()))
    again = pipeline.run_pipeline(data, pipeline.RunConfig(options=FAST))
    status = {s.name: s.status for s in again.steps}
    assert status["render"] == status["query"] == "up to date"  # recorded before the interruption
    assert status["export-mesh"] == "done" and (data / "mesh.ply").is_file()


def test_interrupted_training_resumes_on_the_next_run(ran: tuple[Path, pipeline.RunResult], monkeypatch: pytest.MonkeyPatch) -> None:
    data, _ = ran
    (data / "stage1.ply").unlink()
    options = {**FAST, "train-1": {"iterations": 60, "save_every": 0}}

    def ctrl_c_at_30(task: str, done: int, total: int | None = None, **metrics: object) -> None:
        if task == "train" and done == 30:
            os.kill(os.getpid(), signal.SIGINT)  # the training loop's handler finishes the iteration and saves

    with pytest.raises(Interrupted, match=r"stopped in step train 1: training stopped by SIGINT at iteration 30"):
        pipeline.run_pipeline(data, pipeline.RunConfig(options=options), ctrl_c_at_30)
    calls = []
    real = pipeline.run_train
    monkeypatch.setattr(pipeline, "run_train", lambda *a, **k: calls.append(k["resume"]) or real(*a, **k))
    again = pipeline.run_pipeline(data, pipeline.RunConfig(options=options))
    assert calls == [True, False, False]  # stage 1 resumes; stages 2 and 3 start afresh from the new stage1.ply
    assert {s.name: s.status for s in again.steps}["train 1"] == "done"
    assert again.steps[3].summary["iterations"] == 60


def test_bad_input(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    r = subprocess.run([*LANGSURF, "run", str(tmp_path / "empty"), "--quiet"], capture_output=True, text=True)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "empty" in r.stderr
    (tmp_path / "bad.toml").write_text("[train-1]\niteration = 3\n")
    with pytest.raises(LangsurfError, match=r"\[train-1\]: unknown option iteration"):
        pipeline.run_pipeline(tmp_path / "empty", pipeline.RunConfig(options=pipeline.read_options(tmp_path / "bad.toml")))


@pytest.mark.slow
def test_demo_scene_end_to_end(tmp_path: Path) -> None:
    """Issue 20's acceptance run: a fresh default synthetic scene (24 views, 320x240), unattended."""
    data = tmp_path / "demo"
    generate(data, SynthConfig())
    r = subprocess.run([*LANGSURF, "run", str(data), "--json", "--quiet"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout.splitlines()[-1])
    assert summary["render"]["psnr"] > 24
    check_report(Path(summary["report"]))


def test_report_shows_the_3d_answer_and_the_removal(tiny_scene: Path, field_folder: Path, tmp_path: Path) -> None:
    """The query 3D / remove step on a field that selects something (the hand-made red boxes), then the report."""
    data = tmp_path / "scene"
    shutil.copytree(tiny_scene, data)
    for name in ("stage3.ply", "autoencoder.h5"):
        shutil.copy(field_folder / name, data / name)
    c = pipeline._Context(data, pipeline.RunConfig(texts=["red"]), lambda *a, **k: None)
    _, summary = pipeline._query_3d(c)
    red = summary["texts"]["red"]
    assert red["selected"] == 250 and red["removed"] >= 250 and (data / "query/red.ply").is_file() and (data / "query/red_removed.ply").is_file()
    steps = {"query 3D / remove": {"name": "query 3D / remove", "status": "done", "seconds": 1.0, "summary": summary}}
    sources = check_report(report.write_report(data, data / "report", steps, ["red"]))
    for kind, folder in (("answer", "extracted"), ("removed", "removed")):
        assert sum(src.startswith(f"query/red/{folder}/") for src in sources) == len(red["renders"][kind]) > 0
