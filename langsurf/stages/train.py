"""`langsurf train --stage N`: optimise Gaussians against the posed photos of `scene.h5`.

Stage 1 (this module): 3DGS photometric training (0.8 L1 + 0.2 D-SSIM) with PGSR's flatten loss, 3DGS
learning-rate schedules, SH degree ramp and densification. Stages 2 and 3 (language and instance features)
will add their own `run_stage2/3` beside `run_stage1`, sharing the view loading and the training loop pieces.

Training runs in the world frame of the input poses, so `stage1.ply` overlays the user's COLMAP model; the
scene's normalisation scale only sets the size-dependent thresholds and the position learning rate.
"""

from __future__ import annotations

import dataclasses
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
from typing import Any

import cv2
import numpy as np
import torch
from torch import Tensor

from langsurf.errors import LangsurfError
from langsurf.formats import checkpoint as ckpt_format
from langsurf.formats import gaussians as ply_format
from langsurf.formats import scene as scene_format
from langsurf.formats.common import file_digest
from langsurf.progress import Progress, no_progress
from langsurf.splat import losses
from langsurf.splat.densify import DensifyStrategy
from langsurf.splat.gaussians import Gaussians, init_from_points
from langsurf.splat.rasterize import RenderCamera, RenderOutput, rasterize

STAGES = (1, 2, 3)
AUTO_MAX_SIDE = 320  # auto downscale: the smallest power of two that brings the longer side to this


@dataclass
class TrainPaths:
    scene: Path  # scene.h5; its images are found relative to its folder
    out: Path  # the PLY to write (stage1.ply); the checkpoint goes beside it (.ckpt)
    test_scene: Path | None = None  # a second scene.h5 in the same world frame whose images are all test views

    @property
    def checkpoint(self) -> Path:
        return self.out.with_suffix(".ckpt")


@dataclass
class TrainConfig:
    """Options of `langsurf train`. None means "scale to the scene" (see `resolve`)."""

    stage: int = 1
    iterations: int | None = None  # auto: 180 per training view, between 2000 and 7000 (paper: 7000)
    downscale: int | None = None  # auto: power of two bringing the longer image side to <= 320 px
    eval_split: str = "every8"  # "every8": every 8th image is a test view; "none": train on all
    seed: int = 0
    sh_degree: int = 3
    sh_every: int | None = None  # raise the SH degree every this many iterations; auto: iterations / 7
    max_gaussians: int | None = None  # auto: one per pixel of a (downscaled) training image
    densify_from: int | None = None  # auto: iterations / 14 (3DGS at 7k: 500)
    densify_until: int | None = None  # auto: iterations / 2 (3DGS: 15k of 30k)
    densify_every: int | None = None  # auto: iterations / 70, at least 20 (3DGS at 7k: 100)
    opacity_reset_every: int | None = None  # auto: 3/7 of the iterations (3DGS at 7k: 3000)
    grad_threshold: float = 0.0002
    init_opacity: float = 0.1
    random_points: int = 5000  # initial points when scene.h5 has no sparse points
    lr_means: float = 1.6e-4  # x scene extent, decays exponentially to lr_means_final at lr_means_steps
    lr_means_final: float = 1.6e-6
    # auto: iterations x 30/7. 3DGS decays over 30k steps and its 7k-iteration result (the paper's stage 1) stops
    # at 7/30 of the decay; decaying fully within a short run froze the positions too early (synthetic scene,
    # 2000 its: 29.5 dB held out with a full decay, 30.1 dB at 7/30 of a longer one).
    lr_means_steps: int | None = None
    lr_scales: float = 0.005
    lr_quats: float = 0.001
    lr_opacity: float = 0.05
    lr_sh: float = 0.0025  # DC; the higher coefficients get lr_sh / 20
    l1_weight: float = 0.8
    ssim_weight: float = 0.2
    flatten_weight: float = 100.0
    background: str = "black"  # "black" or "white"
    save_every: int = 1000  # checkpoint every this many iterations (0: only at the end and on Ctrl-C)
    eval_every: int = 0  # evaluate the test views every this many iterations (0: only at the end)
    backend: str = "auto"

    def resolve(self, n_train: int, width: int, height: int) -> "TrainConfig":
        """A copy with every automatic field filled in from the scene (training views, image size)."""
        it = self.iterations or int(min(7000, max(2000, 180 * n_train)))
        return dataclasses.replace(
            self,
            iterations=it,
            max_gaussians=self.max_gaussians or width * height,
            sh_every=self.sh_every or max(1, it // 7),
            lr_means_steps=self.lr_means_steps or (30 * it) // 7,
            densify_from=self.densify_from if self.densify_from is not None else it // 14,
            densify_until=self.densify_until if self.densify_until is not None else it // 2,
            densify_every=self.densify_every or max(20, it // 70),
            opacity_reset_every=self.opacity_reset_every if self.opacity_reset_every is not None else (3 * it) // 7,
        )


# Options that do not change the result (excluded from the up-to-date key and the resume check).
_RUNTIME_OPTIONS = ("save_every", "eval_every", "backend")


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


@dataclass
class View:
    """One posed photo, downscaled, ready to render against."""

    name: str
    camera: RenderCamera
    image: Tensor  # [H, W, 3] float32 in [0, 1]


def downscale_for(width: int, height: int, requested: int | None) -> int:
    if requested is not None:
        if requested < 1:
            raise LangsurfError(f"--downscale must be >= 1, got {requested}")
        return requested
    factor = 1
    while max(width, height) / factor > AUTO_MAX_SIDE:
        factor *= 2
    return factor


def load_views(scene_path: Path, scene: scene_format.Scene, downscale: int) -> tuple[list[View], dict[str, str]]:
    """Every image of `scene`, checked against its camera and downscaled; also {name: sha256} of the files.

    Missing images, images whose size differs from their camera's and images whose content differs from the
    digest scene.h5 recorded are a LangsurfError.
    """
    views, digests = [], {}
    root = scene_path.parent
    missing = [img.name for i, img in enumerate(scene.images) if not scene.image_path(root, i).is_file()]
    if missing:
        more = f" and {len(missing) - 3} more" if len(missing) > 3 else ""
        raise LangsurfError(
            f"{scene_path}: images not found in {root / scene.image_dir}: {', '.join(missing[:3])}{more}; "
            "is this scene.h5 from another scene, or were the images moved?"
        )
    for i, img in enumerate(scene.images):
        path = scene.image_path(root, i)
        pixels = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if pixels is None:
            raise LangsurfError(f"{path}: not a readable image")
        cam = scene.cameras[img.camera]
        if pixels.shape[:2] != (cam.height, cam.width):
            raise LangsurfError(
                f"{path}: image is {pixels.shape[1]}x{pixels.shape[0]} but its camera in {scene_path} is "
                f"{cam.width}x{cam.height}; is this scene.h5 from another scene (rerun langsurf colmap)?"
            )
        w, h = max(1, round(cam.width / downscale)), max(1, round(cam.height / downscale))
        if downscale != 1:
            pixels = cv2.resize(pixels, (w, h), interpolation=cv2.INTER_AREA)
        rgb = torch.from_numpy(cv2.cvtColor(pixels, cv2.COLOR_BGR2RGB)).float() / 255.0
        sx, sy = w / cam.width, h / cam.height
        K = torch.tensor([[cam.fx * sx, 0, cam.cx * sx], [0, cam.fy * sy, cam.cy * sy], [0, 0, 1]], dtype=torch.float32)
        viewmat = torch.from_numpy(img.world_to_camera).float()
        near = 0.01 / scene.scale  # 1% of the normalised radius, in world units
        views.append(View(img.name, RenderCamera(viewmat, K, w, h, near=near), rgb))
        digests[img.name] = file_digest(path)
    scene_format.check_image_digests(scene, scene_path, digests)
    return views, digests


def split_views(views: list[View], eval_split: str) -> tuple[list[View], list[View]]:
    """(train, test): every 8th view (index 0, 8, 16, ...) is a test view, as 3DGS's LLFF hold-out."""
    if eval_split == "none":
        return views, []
    if eval_split != "every8":
        raise LangsurfError(f"--eval-split must be every8 or none, got {eval_split!r}")
    return [v for i, v in enumerate(views) if i % 8], [v for i, v in enumerate(views) if i % 8 == 0]


def render_view(g: Gaussians, camera: RenderCamera, sh_degree: int, background: Tensor, backend: str) -> RenderOutput:
    return rasterize(g.means, g.quats, g.scales, g.opacities, g.sh, camera, background=background, sh_degree=sh_degree, backend=backend)


def gaussians_to_data(g: Gaussians, provenance: dict[str, Any]) -> ply_format.GaussianData:
    p = {name: t.detach().cpu().numpy() for name, t in g.params.items()}
    return ply_format.GaussianData(
        means=p["means"], sh_dc=p["sh_dc"][:, 0, :], sh_rest=p["sh_rest"], opacity_logits=p["opacity_logits"],
        log_scales=p["log_scales"], quats=p["quats"], features={f: p[f] for f in g.features()}, provenance=provenance,
    )


def data_to_gaussians(data: ply_format.GaussianData) -> Gaussians:
    tensors = {
        "means": data.means, "log_scales": data.log_scales, "quats": data.quats, "opacity_logits": data.opacity_logits,
        "sh_dc": data.sh_dc[:, None, :], "sh_rest": data.sh_rest, **data.features,
    }
    return Gaussians.from_tensors({k: torch.from_numpy(np.ascontiguousarray(v)).float() for k, v in tensors.items()}, data.sh_degree)


def background_tensor(name: str) -> Tensor:
    if name not in ("black", "white"):
        raise LangsurfError(f"--background must be black or white, got {name!r}")
    return torch.ones(3) if name == "white" else torch.zeros(3)


def evaluate(g: Gaussians, views: list[View], sh_degree: int, background: Tensor, backend: str) -> tuple[float, float]:
    """Mean PSNR and SSIM over `views` (NaN when there are none)."""
    if not views:
        return math.nan, math.nan
    psnrs, ssims = [], []
    with torch.no_grad():
        for v in views:
            color = render_view(g, v.camera, sh_degree, background, backend).color.clamp(0, 1)
            psnrs.append(losses.psnr(color, v.image))
            ssims.append(float(losses.ssim(color, v.image)))
    return float(np.mean(psnrs)), float(np.mean(ssims))


def view_order(seed: int, iteration: int, n: int) -> int:
    """Index of the training view of (0-based) `iteration`: a fresh permutation per epoch, a pure function of
    seed and iteration, so a resumed run sees the same views as an uninterrupted one."""
    epoch, k = divmod(iteration, n)
    return int(np.random.default_rng([seed, epoch]).permutation(n)[k])


def position_lr(config: TrainConfig, extent: float, iteration: int) -> float:
    """3DGS's exponential decay from lr_means to lr_means_final over lr_means_steps, scaled by the scene extent."""
    t = min(iteration / max(config.lr_means_steps or config.iterations or 1, 1), 1.0)
    return extent * math.exp((1 - t) * math.log(config.lr_means) + t * math.log(config.lr_means_final))


def make_optimizer(g: Gaussians, config: TrainConfig, extent: float) -> torch.optim.Adam:
    lrs = {
        "means": config.lr_means * extent, "log_scales": config.lr_scales, "quats": config.lr_quats,
        "opacity_logits": config.lr_opacity, "sh_dc": config.lr_sh, "sh_rest": config.lr_sh / 20,
    }
    groups = [{"params": [p], "lr": lrs[name], "name": name} for name, p in g.params.items() if name in lrs]
    return torch.optim.Adam(groups, eps=1e-15, fused=True)  # fused: ~4x faster than the per-tensor loop on CPU


def _key(digests: dict[str, Any], options: dict[str, Any]) -> str:
    relevant = {k: v for k, v in options.items() if k not in _RUNTIME_OPTIONS}
    return hashlib.sha256(json.dumps({"inputs": digests, "options": relevant}, sort_keys=True, default=str).encode()).hexdigest()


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


def run_train(paths: TrainPaths, config: TrainConfig, progress: Progress = no_progress, resume: bool = False, force: bool = False) -> TrainResult:
    """Train stage `config.stage`. Stages 2 and 3 are not implemented yet."""
    if config.stage not in STAGES:
        raise LangsurfError(f"--stage must be one of {', '.join(map(str, STAGES))}, got {config.stage}")
    if config.stage != 1:
        stage1 = paths.out.parent / "stage1.ply"
        if not stage1.is_file():
            raise LangsurfError(f"{stage1} not found: run `langsurf train --stage 1` first")
        raise LangsurfError(f"stage {config.stage} is not implemented yet")
    return run_stage1(paths, config, progress, resume, force)


def run_stage1(paths: TrainPaths, config: TrainConfig, progress: Progress = no_progress, resume: bool = False, force: bool = False) -> TrainResult:
    scene = scene_format.read(paths.scene)
    cam0 = scene.cameras[scene.images[0].camera]
    downscale = downscale_for(cam0.width, cam0.height, config.downscale)
    views, digests = load_views(paths.scene, scene, downscale)
    train_views, test_views = split_views(views, config.eval_split)
    inputs: dict[str, Any] = {"scene": file_digest(paths.scene), "images": digests}
    if paths.test_scene is not None:
        test_scene = scene_format.read(paths.test_scene)
        extra, extra_digests = load_views(paths.test_scene, test_scene, downscale)
        test_views += extra
        inputs.update(test_scene=file_digest(paths.test_scene), test_images=extra_digests)
    if not train_views:
        raise LangsurfError(f"{paths.scene}: no training views left after the hold-out split; use --eval-split none")
    w, h = train_views[0].camera.width, train_views[0].camera.height
    cfg = dataclasses.replace(config.resolve(len(train_views), w, h), downscale=downscale)
    options = dataclasses.asdict(cfg)
    key = _key(inputs, options)

    if paths.out.is_file() and not force and not resume:
        previous = ply_format.read_provenance(paths.out)
        if previous.get("key") == key and "result" in previous:
            r = previous["result"]
            return TrainResult(paths.out, paths.checkpoint, True, r["iterations"], r["seconds"], r.get("cpu_seconds", math.nan), r["gaussians"],
                               _nan(r["train_psnr"]), _nan(r["test_psnr"]), _nan(r["test_ssim"]), len(train_views),
                               len(test_views), w, h, r.get("timing", {}))

    extent = 1.0 / scene.scale
    background = background_tensor(cfg.background)
    loss_cfg = losses.PhotometricLossConfig(cfg.l1_weight, cfg.ssim_weight, cfg.flatten_weight)
    strategy = DensifyStrategy(
        grow_grad2d=cfg.grad_threshold, start_iter=cfg.densify_from, stop_iter=cfg.densify_until,
        every=cfg.densify_every, reset_every=cfg.opacity_reset_every, max_gaussians=cfg.max_gaussians,
    )
    assert cfg.iterations is not None and cfg.sh_every is not None  # filled by resolve()

    if resume:
        ck = ckpt_format.read(paths.checkpoint)
        if ck.key != key or ck.stage != 1:
            raise LangsurfError(f"{paths.checkpoint}: checkpoint is from other inputs or options; rerun without --resume (or with the same options)")
        g = Gaussians.from_tensors(ck.params, ck.sh_degree)
        optimizer = make_optimizer(g, cfg, extent)
        optimizer.load_state_dict(ck.optimizer)
        state, start = ck.densify, ck.iteration
        seconds_before, cpu_before = float(ck.config.get("_seconds", 0.0)), float(ck.config.get("_cpu_seconds", 0.0))
        ckpt_format.set_rng_state(ck.rng)
    else:
        torch.manual_seed(cfg.seed)
        center, radius = scene.center, extent
        g = init_from_points(scene.points_xyz, scene.points_rgb, cfg.sh_degree, cfg.init_opacity,
                             bounds=(center - radius, center + radius), random_points=cfg.random_points, seed=cfg.seed,
                             orient=cfg.flatten_weight > 0)
        optimizer = make_optimizer(g, cfg, extent)
        state, start, seconds_before, cpu_before = strategy.initialize_state(), 0, 0.0, 0.0

    def save(iteration: int, seconds: float, cpu_seconds: float) -> None:
        ckpt_format.write(paths.checkpoint, ckpt_format.Checkpoint(
            stage=1, iteration=iteration, params={k: v.detach().clone() for k, v in g.params.items()},
            sh_degree=g.sh_degree, optimizer=optimizer.state_dict(), densify=state, rng=ckpt_format.rng_state(),
            config={**options, "_seconds": seconds, "_cpu_seconds": cpu_seconds}, key=key,
        ))

    timing = {k: 0.0 for k in ("render", "loss", "backward", "step", "densify")}
    psnr_ema = math.nan
    loop_start, cpu_start = time.perf_counter(), time.process_time()
    done = start
    with _catch_signals() as stop:
        for it in range(start, cfg.iterations):
            t0 = time.perf_counter()
            view = train_views[view_order(cfg.seed, it, len(train_views))]
            for group in optimizer.param_groups:
                if group["name"] == "means":
                    group["lr"] = position_lr(cfg, extent, it)
            sh_degree = min(it // cfg.sh_every, cfg.sh_degree)
            out = render_view(g, view.camera, sh_degree, background, cfg.backend)
            strategy.step_pre_backward(out)
            t1 = time.perf_counter()
            loss, _ = losses.photometric_loss(out.color, view.image, g.scales, scene.scale, loss_cfg)
            t2 = time.perf_counter()
            loss.backward()
            t3 = time.perf_counter()
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
            t4 = time.perf_counter()
            strategy.step_post_backward(g.params, optimizer, state, it + 1, out, view.camera.width, view.camera.height, extent)
            t5 = time.perf_counter()
            for name, dt in zip(timing, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4)):
                timing[name] += dt
            done = it + 1
            p = losses.psnr(out.color.detach(), view.image)
            psnr_ema = p if math.isnan(psnr_ema) else 0.9 * psnr_ema + 0.1 * p
            seconds = seconds_before + time.perf_counter() - loop_start
            cpu_seconds = cpu_before + time.process_time() - cpu_start
            metrics: dict[str, Any] = {"loss": float(loss.detach()), "psnr": psnr_ema, "gaussians": len(g)}
            if cfg.eval_every and done % cfg.eval_every == 0 and test_views:
                t5, cpu_eval_start = time.perf_counter(), time.process_time()
                metrics["test_psnr"], metrics["test_ssim"] = evaluate(g, test_views, sh_degree, background, cfg.backend)
                metrics["seconds"], metrics["cpu_seconds"] = seconds, cpu_seconds
                loop_start += time.perf_counter() - t5  # evaluation does not count as training time
                cpu_start += time.process_time() - cpu_eval_start
            if done % 10 == 0 or done == cfg.iterations or "test_psnr" in metrics:
                progress("train", done, cfg.iterations, **metrics)
            if stop.signal is not None:
                save(done, seconds, cpu_seconds)
                raise KeyboardInterrupt(f"training interrupted at iteration {done}; checkpoint saved to {paths.checkpoint}, continue with --resume")
            if cfg.save_every and done % cfg.save_every == 0 and done < cfg.iterations:
                save(done, seconds, cpu_seconds)
    seconds = seconds_before + time.perf_counter() - loop_start
    cpu_seconds = cpu_before + time.process_time() - cpu_start
    final_degree = min(max(cfg.iterations - 1, 0) // cfg.sh_every, cfg.sh_degree)
    train_psnr, _ = evaluate(g, train_views, final_degree, background, cfg.backend)
    test_psnr, test_ssim = evaluate(g, test_views, final_degree, background, cfg.backend)
    ran = max(done - start, 1)
    per_it = {k: v / ran for k, v in timing.items()}
    result = TrainResult(paths.out, paths.checkpoint, False, cfg.iterations, seconds, cpu_seconds, len(g), train_psnr, test_psnr, test_ssim,
                         len(train_views), len(test_views), w, h, per_it)
    save(cfg.iterations, seconds, cpu_seconds)
    provenance = {
        "key": key, "stage": 1, "inputs": inputs, "options": options,
        "frame": "world frame and units of the input poses of scene.h5",
        "normalization": {"center": [float(c) for c in scene.center], "scale": float(scene.scale)},
        "test_views": [v.name for v in test_views],
        "result": {k: getattr(result, k) for k in ("iterations", "seconds", "cpu_seconds", "gaussians", "train_psnr", "test_psnr", "test_ssim", "timing")},
    }
    ply_format.write(paths.out, gaussians_to_data(g, json.loads(json.dumps(provenance, default=_json_default))))
    return result


def _nan(v: Any) -> float:
    return math.nan if v is None else float(v)


def _json_default(v: Any) -> Any:
    return str(v)
