"""The one training loop of every stage: up-to-date key, checkpoint and resume, SIGINT/SIGTERM, timing,
evaluation cadence, progress and provenance. What a stage trains, and how, comes from its `StageSpec`.

A run, in order: `spec.setup(paths)` reads the inputs and resolves the options; if the output PLY records the
same key (input digests + options) the run is up to date and returns at once. Otherwise the Gaussians come from
the checkpoint (`resume`) or from `spec.init_gaussians()` after seeding torch; then per iteration:
`spec.before_iteration` (schedules), `spec.render`, `spec.loss`, backward, Adam step, densification when the
spec has a strategy. Ctrl-C or SIGTERM finishes the iteration, writes the checkpoint and raises `Interrupted`.
"""

from __future__ import annotations

import hashlib
import json
import math
import signal
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import torch
from torch import Tensor

from langsurf.errors import Interrupted, LangsurfError
from langsurf.formats import checkpoint as ckpt_format
from langsurf.formats import gaussians as ply_format
from langsurf.formats.common import check_writable
from langsurf.progress import Progress, no_progress
from langsurf.scene_folder import View
from langsurf.splat import losses
from langsurf.splat.densify import DensifyStrategy
from langsurf.splat.gaussians import Gaussians
from langsurf.splat.rasterize import RenderOutput
from langsurf.training.common import evaluate, gaussians_to_data, make_optimizer, view_order

# Options that do not change the result (excluded from the up-to-date key and the resume check).
RUNTIME_OPTIONS = ("save_every", "eval_every", "backend")
TIMED_PHASES = ("render", "loss", "backward", "step", "densify")


class CheckpointMismatch(LangsurfError):
    """--resume with a checkpoint of other inputs, options or stage; `langsurf run` then starts the stage again."""


@dataclass
class TrainPaths:
    scene: Path  # scene.h5; its images are found relative to its folder
    out: Path  # the PLY to write (stageN.ply); the checkpoint goes beside it (.ckpt)
    test_scene: Path | None = None  # a second scene.h5 in the same world frame whose images are all test views
    init: Path | None = None  # a 3DGS PLY (graphdeco's or langsurf's, same world frame) to start from, not scene.h5's points
    hcam: Path | None = None  # stages 2, 3: hcam.h5 (default: beside scene.h5)
    autoencoder: Path | None = None  # stages 2, 3: autoencoder.h5 (default: beside scene.h5)
    previous: Path | None = None  # stages 2, 3: the PLY to start from (default: stage<N-1>.ply beside `out`)

    @property
    def checkpoint(self) -> Path:
        return self.out.with_suffix(".ckpt")


@dataclass
class Setup:
    """What a stage's inputs and options resolve to, before any training."""

    train_views: list[View]
    test_views: list[View]
    inputs: dict[str, Any]  # content digests of every input: with the options, the up-to-date key
    options: dict[str, Any]  # every resolved option, recorded; all but RUNTIME_OPTIONS enter the key
    iterations: int
    seed: int
    extent: float  # world radius of the scene (1 / its normalisation scale): densification's size unit
    background: Tensor  # [3]
    backend: str
    save_every: int  # checkpoint every this many iterations (0: only at the end and on Ctrl-C)
    eval_every: int  # evaluate the test views every this many iterations (0: only at the end)
    provenance: dict[str, Any] = field(default_factory=dict)  # stage-specific entries (frame, normalisation)


class StageSpec(Protocol):
    """What one training stage declares; the loop does everything else."""

    number: int  # 1, 2 or 3: recorded in the checkpoint and the provenance
    densify: DensifyStrategy | None  # None: the Gaussian set keeps its size
    frozen: tuple[str, ...]  # parameters present but not trained
    last_terms: dict[str, float]  # the latest `loss` call's terms by name (progress shows them)

    def setup(self, paths: TrainPaths) -> Setup:
        """Read and check the inputs, resolve the automatic options. Called first, once."""

    def init_gaussians(self) -> Gaussians:
        """The Gaussians of a fresh run (torch is seeded with the seed before)."""

    def learning_rates(self) -> dict[str, float]:
        """{parameter name: initial learning rate} of every trained parameter."""

    def before_iteration(self, optimizer: torch.optim.Optimizer, iteration: int) -> None:
        """Learning-rate schedules and the like, before the 0-based `iteration`."""

    def sh_degree(self, iteration: int) -> int:
        """The SH degree rendered at the 0-based `iteration`."""

    def render(self, g: Gaussians, view: View, iteration: int) -> RenderOutput: ...

    def loss(self, g: Gaussians, view: View, out: RenderOutput, iteration: int) -> Tensor:
        """The scalar loss of one iteration."""


@dataclass
class TrainResult:
    ply: Path
    checkpoint: Path
    up_to_date: bool
    iterations: int
    seconds: float  # wall-clock training time (evaluation excluded)
    cpu_seconds: float  # process CPU time of the training loop (all threads): a load-independent cost
    gaussians: int
    train_psnr: float
    test_psnr: float  # NaN when there are no test views
    test_ssim: float
    train_views: int
    test_views: int
    width: int
    height: int
    timing: dict[str, float] = field(default_factory=dict)  # seconds per iteration by phase


_RECORDED = ("iterations", "seconds", "cpu_seconds", "gaussians", "train_psnr", "test_psnr", "test_ssim", "timing")


def run_stage(
    spec: StageSpec, paths: TrainPaths, progress: Progress = no_progress, resume: bool = False, force: bool = False,
    replace_stale: bool = False,
) -> TrainResult:
    """Train one stage as `spec` declares; see the module docstring. `replace_stale`: replace a PLY (and a
    checkpoint) that langsurf made from other inputs or options, as `langsurf run` does when an input changed;
    another tool's PLY is still refused."""
    check_writable(paths.out.parent)  # before the training, not when it first saves
    s = spec.setup(paths)
    key = _key(s.inputs, s.options)
    w, h = s.train_views[0].camera.width, s.train_views[0].camera.height

    def result(up_to_date: bool, r: dict[str, Any]) -> TrainResult:
        return TrainResult(paths.out, paths.checkpoint, up_to_date, r["iterations"], r["seconds"], _nan(r.get("cpu_seconds")), r["gaussians"],
                           _nan(r["train_psnr"]), _nan(r["test_psnr"]), _nan(r["test_ssim"]), len(s.train_views),
                           len(s.test_views), w, h, r.get("timing", {}))

    if paths.out.is_file() and not force and not resume:
        previous = ply_format.read_provenance(paths.out)
        if previous.get("key") == key and "result" in previous:
            return result(True, previous["result"])
        made = "with other inputs or options" if previous else "by another tool"
        if not (replace_stale and previous):
            raise LangsurfError(f"{paths.out} exists and was made {made}; pass --force to replace it, or --out to write elsewhere")
    if paths.checkpoint.is_file() and not force and not resume and not replace_stale:
        raise LangsurfError(
            f"{paths.checkpoint}: a checkpoint of an earlier run exists; continue it with --resume, or pass --force to start again"
        )

    if resume:
        ck = ckpt_format.read(paths.checkpoint)
        if ck.key != key or ck.stage != spec.number:
            raise CheckpointMismatch(
                f"{paths.checkpoint}: checkpoint is from other inputs or options; resume with the same options, or pass --force without --resume to start again"
            )
        g = Gaussians.from_tensors(ck.params, ck.sh_degree)
        optimizer = make_optimizer(g, spec.learning_rates(), spec.frozen)
        optimizer.load_state_dict(ck.optimizer)
        state, start = ck.densify, ck.iteration
        seconds_before, cpu_before = float(ck.config.get("_seconds", 0.0)), float(ck.config.get("_cpu_seconds", 0.0))
        ckpt_format.set_rng_state(ck.rng)
    else:
        torch.manual_seed(s.seed)
        g = spec.init_gaussians()
        optimizer = make_optimizer(g, spec.learning_rates(), spec.frozen)
        state = spec.densify.initialize_state() if spec.densify is not None else {}
        start, seconds_before, cpu_before = 0, 0.0, 0.0

    def save(iteration: int, seconds: float, cpu_seconds: float) -> None:
        ckpt_format.write(paths.checkpoint, ckpt_format.Checkpoint(
            stage=spec.number, iteration=iteration, params={k: v.detach().clone() for k, v in g.params.items()},
            sh_degree=g.sh_degree, optimizer=optimizer.state_dict(), densify=state, rng=ckpt_format.rng_state(),
            config={**s.options, "_seconds": seconds, "_cpu_seconds": cpu_seconds}, key=key,
        ))

    timing = {k: 0.0 for k in TIMED_PHASES}
    psnr_ema = math.nan
    loop_start, cpu_start = time.perf_counter(), time.process_time()
    done = start
    with _catch_signals() as stop:
        for it in range(start, s.iterations):
            t0 = time.perf_counter()
            view = s.train_views[view_order(s.seed, it, len(s.train_views))]
            spec.before_iteration(optimizer, it)
            out = spec.render(g, view, it)
            if spec.densify is not None:
                spec.densify.step_pre_backward(out)
            t1 = time.perf_counter()
            loss = spec.loss(g, view, out, it)
            t2 = time.perf_counter()
            loss.backward()
            t3 = time.perf_counter()
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
            t4 = time.perf_counter()
            if spec.densify is not None:
                spec.densify.step_post_backward(g.params, optimizer, state, it + 1, out, view.camera.width, view.camera.height, s.extent)
            t5 = time.perf_counter()
            for name, dt in zip(timing, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4)):
                timing[name] += dt
            done = it + 1
            p = losses.psnr(out.color.detach(), view.image)
            psnr_ema = p if math.isnan(psnr_ema) else 0.9 * psnr_ema + 0.1 * p
            seconds = seconds_before + time.perf_counter() - loop_start
            cpu_seconds = cpu_before + time.process_time() - cpu_start
            metrics: dict[str, Any] = {"loss": float(loss.detach()), **spec.last_terms, "psnr": psnr_ema, "gaussians": len(g)}
            if s.eval_every and done % s.eval_every == 0 and s.test_views:
                t_eval, cpu_eval = time.perf_counter(), time.process_time()
                metrics["test_psnr"], metrics["test_ssim"] = evaluate(g, s.test_views, spec.sh_degree(it), s.background, s.backend)
                metrics["seconds"], metrics["cpu_seconds"] = seconds, cpu_seconds
                loop_start += time.perf_counter() - t_eval  # evaluation does not count as training time
                cpu_start += time.process_time() - cpu_eval
            if done % 10 == 0 or done == s.iterations or "test_psnr" in metrics:
                progress("train", done, s.iterations, **metrics)
            if stop.signal is not None:
                save(done, seconds, cpu_seconds)
                raise Interrupted(
                    f"training stopped by {signal.Signals(stop.signal).name} at iteration {done} of {s.iterations}; "
                    f"checkpoint saved to {paths.checkpoint}; continue with the same command and --resume"
                )
            if s.save_every and done % s.save_every == 0 and done < s.iterations:
                save(done, seconds, cpu_seconds)
    seconds = seconds_before + time.perf_counter() - loop_start
    cpu_seconds = cpu_before + time.process_time() - cpu_start
    final_degree = spec.sh_degree(max(s.iterations - 1, 0))
    train_psnr, _ = evaluate(g, s.train_views, final_degree, s.background, s.backend)
    test_psnr, test_ssim = evaluate(g, s.test_views, final_degree, s.background, s.backend)
    ran = max(done - start, 1)
    recorded = {
        "iterations": s.iterations, "seconds": seconds, "cpu_seconds": cpu_seconds, "gaussians": len(g), "train_psnr": train_psnr,
        "test_psnr": test_psnr, "test_ssim": test_ssim, "timing": {k: v / ran for k, v in timing.items()},
    }
    save(s.iterations, seconds, cpu_seconds)
    provenance = {
        "key": key, "stage": spec.number, "inputs": s.inputs, "options": s.options, **s.provenance,
        "test_views": [v.name for v in s.test_views], "result": recorded,
    }
    ply_format.write(paths.out, gaussians_to_data(g, json.loads(json.dumps(provenance, default=str))))
    return result(False, recorded)


def _key(digests: dict[str, Any], options: dict[str, Any]) -> str:
    relevant = {k: v for k, v in options.items() if k not in RUNTIME_OPTIONS}
    return hashlib.sha256(json.dumps({"inputs": digests, "options": relevant}, sort_keys=True, default=str).encode()).hexdigest()


def _nan(v: Any) -> float:
    return math.nan if v is None else float(v)


class _StopFlag:
    """Set by SIGINT/SIGTERM: the loop finishes its iteration, saves a checkpoint, then stops."""

    def __init__(self) -> None:
        self.signal: int | None = None


@contextmanager
def _catch_signals() -> Iterator[_StopFlag]:
    flag = _StopFlag()
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return

    def handler(signum: int, frame: Any) -> None:
        flag.signal = signum

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield flag
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
