"""`langsurf run DATA`: every stage in order, each skipped when up to date, then the report.

Steps (`STEPS`, in order): colmap -> extract-hcam -> fit-autoencoder -> train 1, 2, 3 -> render (stage-1 renders
against the photos) -> query (the 2D answer of each `--text`; on a `langsurf synth` scene its categories by
default) -> query 3D / remove (per text: the selected Gaussians DATA/query/<text>.ply, the scene without them
DATA/query/<text>_removed.ply, renders of both for the report) -> evaluate (where the synth ground truth
DATA/gt/points.ply and gt/scene.json exist, gt/labels/ too for 2D; skipped elsewhere) -> export-mesh -> report
(DATA/report/index.html). Adding a step is one line in STEPS.

Up to date: colmap, extract-hcam, fit-autoencoder and train keep their own key (inputs' digests + options) in
their artifact and return at once when it matches. The other steps are keyed here: the digests of their input
files and their options, recorded in DATA/run.json when the step finishes. A step whose inputs changed reruns,
and so does every step after it that reads its output.

Options: a TOML file (`--config run.toml`) with one table per step, whose keys are the fields of that stage's
config dataclass, e.g. `[train-1]\\niterations = 3000` or `[export-mesh]\\nvoxel_size = 0.02`.

Ctrl-C stops the step in progress with a message naming it; the next `langsurf run` continues there (training
resumes from its checkpoint, extract-hcam keeps the images it finished).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from langsurf import report, scene_folder
from langsurf.errors import Interrupted, LangsurfError, listing
from langsurf.formats.common import atomic_path, file_digest
from langsurf.progress import Progress, no_progress
from langsurf.field import field_ply
from langsurf.stages.colmap import ColmapConfig, run_colmap
from langsurf.stages.edit import EditConfig, EditPaths, run_edit
from langsurf.stages.evaluate import EvaluateConfig, EvaluatePaths, run_evaluate
from langsurf.stages.export_mesh import ExportMeshConfig, ExportMeshPaths, newest_stage_ply, run_export_mesh
from langsurf.stages.extract_hcam import ExtractHcamConfig, run_extract_hcam
from langsurf.stages.fit_autoencoder import FitAutoencoderConfig, run_fit_autoencoder
from langsurf.stages.query import Query3DConfig, Query3DPaths, QueryConfig, QueryPaths, run_query, run_query_3d
from langsurf.stages.render import RenderConfig, RenderPaths, run_render
from langsurf.stages.train import Stage2Config, Stage3Config, TrainConfig, TrainPaths, run_train
from langsurf.training.loop import CheckpointMismatch

RECORD = "run.json"
REPORT_DIR = report.FOLDER
MESH = "mesh.ply"
QUERY_DIR = "query"  # DATA/query/<text>.ply and <text>_removed.ply
GT_POINTS, GT_SCENE, GT_LABELS = "gt/points.ply", "gt/scene.json", "gt/labels"  # written by `langsurf synth`


@dataclass
class RunConfig:
    texts: list[str] | None = None  # None: the categories of a `langsurf synth` scene, else no query
    options: dict[str, dict[str, Any]] = field(default_factory=dict)  # step -> {config field: value}
    force: bool = False  # redo every step


@dataclass
class StepResult:
    name: str
    status: str  # "done", "up to date" or "skipped" (the step has nothing to work on: its summary says why)
    seconds: float
    summary: dict[str, Any] = field(default_factory=dict)


@dataclass
class RunResult:
    data: Path
    steps: list[StepResult]
    report: Path

    @property
    def did_nothing(self) -> bool:
        return all(s.status != "done" for s in self.steps)


class _Context:
    def __init__(self, data: Path, config: RunConfig, progress: Progress) -> None:
        self.data, self.config, self.progress = data, config, progress
        self.scene = data / scene_folder.SCENE
        record = data / RECORD
        self.record: dict[str, str] = json.loads(record.read_text()) if record.is_file() and not config.force else {}
        self.results: dict[str, StepResult] = {}

    def options(self, step: str) -> Any:
        """The config dataclass of `step` (OPTIONS) with the TOML table of `step` applied."""
        return dataclasses.replace(OPTIONS[step], **self.config.options.get(step, {}))

    def keyed(self, step: str, inputs: list[Path], options: Any, work: Callable[[], dict[str, Any]]) -> tuple[bool, dict[str, Any]]:
        """Run `work` unless the record holds the same key for `step`: (up to date, summary)."""
        blob = json.dumps({"inputs": {str(p): file_digest(p) for p in inputs}, "options": options}, sort_keys=True, default=str)
        key = hashlib.sha256(blob.encode()).hexdigest()
        previous = self.record.get(step)
        if isinstance(previous, dict) and previous.get("key") == key:
            return True, previous["summary"]
        summary = work()
        self.record[step] = {"key": key, "summary": summary}
        with atomic_path(self.data / RECORD) as tmp:
            tmp.write_text(json.dumps(self.record, indent=1, default=str))
        return False, summary


def _colmap(c: _Context) -> tuple[bool, dict[str, Any]]:
    r = run_colmap(c.data, dataclasses.replace(c.options("colmap"), force=c.config.force), c.progress)
    return r.up_to_date, {"source": r.source, "images": r.images, "registered": r.registered, "points": r.points,
                          "reprojection_error": r.mean_reprojection_error}  # fmt: skip


def _extract_hcam(c: _Context) -> tuple[bool, dict[str, Any]]:
    r = run_extract_hcam(c.data, dataclasses.replace(c.options("extract-hcam"), force=c.config.force), c.progress)
    return r.up_to_date, {"images": r.images, "encoder": r.encoder, "masks": r.masks, "segments": r.segments}


def _fit_autoencoder(c: _Context) -> tuple[bool, dict[str, Any]]:
    r = run_fit_autoencoder(c.data, dataclasses.replace(c.options("fit-autoencoder"), force=c.config.force), c.progress)
    return r.up_to_date, {"segments": r.segments, "heldout_cosine": r.heldout_cosine}


def _train(stage: int) -> Callable[[_Context], tuple[bool, dict[str, Any]]]:
    def step(c: _Context) -> tuple[bool, dict[str, Any]]:
        paths = TrainPaths(scene=c.scene, out=c.data / scene_folder.stage_ply(stage))
        config = dataclasses.replace(c.options(f"train-{stage}"), stage=stage)
        # an interrupted run left a checkpoint newer than the PLY: continue from it if it has the same key
        resume = paths.checkpoint.is_file() and (not paths.out.is_file() or paths.checkpoint.stat().st_mtime > paths.out.stat().st_mtime)
        try:
            r = run_train(paths, config, c.progress, resume=resume and not c.config.force, force=c.config.force, replace_stale=True)
        except CheckpointMismatch:
            if not resume:
                raise
            r = run_train(paths, config, c.progress, force=c.config.force, replace_stale=True)
        return r.up_to_date, {"gaussians": r.gaussians, "iterations": r.iterations, "test_psnr": r.test_psnr, "test_ssim": r.test_ssim}

    return step


def _render(c: _Context) -> tuple[bool, dict[str, Any]]:
    ply, config = c.data / scene_folder.stage_ply(1), c.options("render")

    def work() -> dict[str, Any]:
        r = run_render(RenderPaths(c.scene, ply, c.data / REPORT_DIR / "render"), config, c.progress)
        return {"psnr": r.psnr, "ssim": r.ssim, "views": r.rows}

    return c.keyed("render", [c.scene, ply], dataclasses.asdict(config), work)


def texts_of(data: Path, texts: list[str] | None) -> list[str]:
    """The queries: `texts`, or the categories of a `langsurf synth` scene (DATA/gt/scene.json), or none."""
    if texts is not None:
        return texts
    meta = data / "gt/scene.json"
    return list(json.loads(meta.read_text())["categories"]) if meta.is_file() else []


def _query(c: _Context) -> tuple[bool, dict[str, Any]]:
    texts, hcam = texts_of(c.data, c.config.texts), c.data / scene_folder.HCAM
    base = c.options("query")

    def work() -> dict[str, Any]:
        answers = {}
        for text in texts:
            r = run_query(QueryPaths(c.scene, hcam, report.query_folder(c.data / REPORT_DIR, text)), dataclasses.replace(base, text=text, force=True), c.progress)
            answers[text] = {"max_relevancy": r.max_relevancy, "levels": r.levels, "views": r.rows, "source": r.source}
        return {"texts": answers}

    # with a stage-2/3 PLY the maps come from the field (query's --source auto), so it is an input too
    lang_ply = scene_folder.newest_stage_ply(c.data)
    inputs = [c.scene, hcam, *([lang_ply, c.data / scene_folder.AUTOENCODER] if lang_ply else [])]
    return c.keyed("query", inputs, {"texts": texts, **dataclasses.asdict(base)}, work)


def _query_3d(c: _Context) -> tuple[bool, dict[str, Any]]:
    texts, ply, autoencoder = texts_of(c.data, c.config.texts), field_ply(c.data, None), c.data / scene_folder.AUTOENCODER
    query, remove = c.options("query-3d"), c.options("remove")

    def work() -> dict[str, Any]:
        answers = {}
        for i, text in enumerate(texts):
            c.progress("query 3D / remove", i, len(texts), text=text)
            stem = report.query_folder(c.data, text)  # DATA/query/<text>
            figures = report.query_folder(c.data / REPORT_DIR, text)
            stem.parent.mkdir(parents=True, exist_ok=True)
            q = run_query_3d(Query3DPaths(c.data, stem.with_suffix(".ply"), ply=ply), dataclasses.replace(query, text=text))
            answer, removed = (run_edit(EditPaths(c.data, stem.with_name(f"{stem.name}_{suffix}.ply"), ply, render=figures / suffix), dataclasses.replace(remove, text=text, keep_inside=inside))
                               for suffix, inside in (("extracted", True), ("removed", False)))  # fmt: skip
            answers[text] = {"selected": q.count, "gaussians": q.gaussians, "level": q.level, "files": [str(f) for f in q.files],
                             "removed": removed.inside, "removed_ply": str(removed.out) if removed.out else None,
                             "renders": {"answer": [str(p) for p in answer.renders], "removed": [str(p) for p in removed.renders]}}  # fmt: skip
        return {"ply": str(ply), "texts": answers}

    return c.keyed("query 3D / remove", [c.scene, ply, autoencoder], {"texts": texts, "query": dataclasses.asdict(query), "remove": dataclasses.asdict(remove)}, work)


def _evaluate(c: _Context) -> tuple[bool, dict[str, Any]]:
    points, categories, labels = c.data / GT_POINTS, c.data / GT_SCENE, c.data / GT_LABELS
    if not (points.is_file() and categories.is_file()):
        return True, {"skipped": f"no ground truth ({GT_POINTS} and {GT_SCENE}, as `langsurf synth` writes)"}
    labels_dir = labels if labels.is_dir() else None
    ply, config = field_ply(c.data, None), c.options("evaluate")
    inputs = [ply, c.data / scene_folder.AUTOENCODER, c.data / scene_folder.HCAM, points, categories] + sorted(labels.glob("*.json"))

    def work() -> dict[str, Any]:
        r = run_evaluate(EvaluatePaths(c.data, points, categories, labels_dir, c.scene, c.data / scene_folder.HCAM, ply), config)
        return {"rows": r.rows, "overall": r.overall, "markdown": r.markdown()}

    return c.keyed("evaluate", inputs, dataclasses.asdict(config), work)


def _export_mesh(c: _Context) -> tuple[bool, dict[str, Any]]:
    ply, config = newest_stage_ply(c.data), c.options("export-mesh")

    def work() -> dict[str, Any]:
        r = run_export_mesh(ExportMeshPaths(c.scene, c.data / MESH, ply), config, c.progress)
        return {"out": r.out, "ply": r.ply, "vertices": r.vertices, "triangles": r.triangles, "seconds": r.seconds}

    return c.keyed("export-mesh", [c.scene, ply], dataclasses.asdict(config), work)


def _report(c: _Context) -> tuple[bool, dict[str, Any]]:
    keys = {name: c.record.get(name, {}).get("key") for name in ("render", "query", "query 3D / remove", "evaluate", "export-mesh")}
    steps = {name: dataclasses.asdict(r) for name, r in c.results.items()}

    def work() -> dict[str, Any]:
        return {"index": report.write_report(c.data, c.data / REPORT_DIR, steps, texts_of(c.data, c.config.texts))}

    inputs = [c.scene, c.data / MESH] + [p for p in (c.data / scene_folder.stage_ply(1),) if p.is_file()]
    return c.keyed("report", inputs, {"keys": keys, "version": report.REPORT_VERSION}, work)


STEPS: list[tuple[str, Callable[[_Context], tuple[bool, dict[str, Any]]]]] = [
    ("colmap", _colmap),
    ("extract-hcam", _extract_hcam),
    ("fit-autoencoder", _fit_autoencoder),
    ("train 1", _train(1)),
    ("train 2", _train(2)),
    ("train 3", _train(3)),
    ("render", _render),
    ("query", _query),
    ("query 3D / remove", _query_3d),
    ("evaluate", _evaluate),
    ("export-mesh", _export_mesh),
    ("report", _report),
]


# The TOML tables of `--config` and the stage config each one sets (its keys are the dataclass's fields).
OPTIONS: dict[str, Any] = {
    "colmap": ColmapConfig(), "extract-hcam": ExtractHcamConfig(), "fit-autoencoder": FitAutoencoderConfig(), "train-1": TrainConfig(),
    "train-2": Stage2Config(), "train-3": Stage3Config(), "render": RenderConfig(), "query": QueryConfig(text=""),
    "query-3d": Query3DConfig(text=""), "remove": EditConfig(text=""), "evaluate": EvaluateConfig(), "export-mesh": ExportMeshConfig(),
}  # fmt: skip


def read_options(path: Path) -> dict[str, dict[str, Any]]:
    """The per-step tables of a `--config` TOML file, checked against OPTIONS."""
    try:
        tables = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise LangsurfError(f"--config {path}: cannot read it as TOML ({e})") from e
    for step, table in tables.items():
        if step not in OPTIONS or not isinstance(table, dict):
            raise LangsurfError(f"--config {path}: [{step}] is not a step with options; the tables are {', '.join(OPTIONS)}")
        names = {f.name for f in dataclasses.fields(OPTIONS[step])}
        unknown = sorted(set(table) - names)
        if unknown:
            raise LangsurfError(f"--config {path}: [{step}]: unknown option {listing(unknown)}; the options are {', '.join(sorted(names))}")
    return tables


def run_pipeline(data: Path, config: RunConfig, progress: Progress = no_progress) -> RunResult:
    """Every step of STEPS on the scene folder `data`; see the module docstring."""
    if not data.is_dir():
        raise LangsurfError(f"{data}: not a folder; give the scene folder (photos in DATA/images/)")
    c = _Context(data, config, progress)
    for name, step in STEPS:
        start = time.perf_counter()
        progress("run", len(c.results), len(STEPS), step=name)
        try:
            up_to_date, summary = step(c)
        except (KeyboardInterrupt, Interrupted) as e:
            detail = f": {e}" if str(e) else ""
            raise Interrupted(f"`langsurf run` stopped in step {name}{detail}; run `langsurf run {data}` again to continue there") from e
        status = "skipped" if "skipped" in summary else "up to date" if up_to_date else "done"
        c.results[name] = StepResult(name, status, time.perf_counter() - start, summary)
    return RunResult(data, list(c.results.values()), data / REPORT_DIR / "index.html")
