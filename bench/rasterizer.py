"""Rasterizer benchmark: forward and forward+backward time per backend, N, resolution and channel count.

    .venv/bin/python bench/rasterizer.py                    # the full table (cpu everywhere, torch on a subset)
    .venv/bin/python bench/rasterizer.py --n 30000 --size 320x240 --channels 12 --runs 21
    .venv/bin/python bench/rasterizer.py --json              # rows as one JSON list on the last line
    LANGSURF_RASTER_PROFILE=1 .venv/bin/python bench/rasterizer.py --n 30000 --size 320x240 --channels 12 --backends cpu

Scene: a fixed random set of Gaussians in front of the camera, with sizes and opacities like a trained 3DGS
scene (log-normal scales with one flat axis, so a few pixels to a few tens of pixels on screen; opacities
spread over (0, 1) with many nearly opaque), SH degree 3 colours; the 640x480 view is the same view at twice
the focal length. "C" counts blended channels: 3 = RGB only, 12 = RGB + 9 extra; depth, normal and plane
distance are always rendered on top. The backward gets a fixed random upstream gradient on every output, so
every gradient path runs, and no loss is timed. Times are medians over --runs after --warmup runs. The
machine's speed drifts by 20% and more from one minute to the next, so the cpu cases are timed in --rounds
rounds: each round times every case in turn, back to back calls of it (its inputs stay in the caches, as
they do in training, where the optimiser has just written them), after one warm-up call. Every row's median
then spans the same minutes, so the rows compare with each other. The torch reference runs after them.
"fwd+bwd CPU ms" is the process CPU time of one forward+backward (all threads together): less sensitive to
other processes than wall time, but still inflated when they share the cores (hyper-threads, caches).
The torch reference is slow: by default it is timed only at N <= --torch-max-n and 320x240.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from collections.abc import Callable

# Before torch loads OpenMP: idle OpenMP threads must sleep, not spin. On this shared 2-core machine spinning
# threads took the core the rasterizer's second thread needed (2 threads ran ~4x slower than 1).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

from langsurf.splat.rasterize import RenderCamera, rasterize  # noqa: E402
from langsurf.runtime import keep_freed_memory  # noqa: E402


def cpu_description() -> str:
    """The CPU model and the widest vector unit the kernel uses on it: timings differ ~2x between AVX-512 and AVX2."""
    model, flags = "unknown cpu", set()
    try:
        for line in open("/proc/cpuinfo"):
            key, _, value = line.partition(":")
            if key.strip() == "model name":
                model = value.strip()
            elif key.strip() in ("flags", "Features"):
                flags = set(value.split())
                break
    except OSError:
        pass
    simd = next((name for flag, name in [("avx512f", "AVX-512"), ("avx2", "AVX2"), ("asimd", "NEON")] if flag in flags),
                "SSE2 or narrower")  # fmt: skip
    return f"{model}, {simd}"


def make_scene(n: int, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    z = 2.0 + 6.0 * torch.rand(n, generator=g)
    # Spread over the view of a 320x240 camera with f = 300 (x/z within +-0.53, y/z within +-0.4), a bit beyond.
    x = (torch.rand(n, generator=g) * 2 - 1) * 0.6 * z
    y = (torch.rand(n, generator=g) * 2 - 1) * 0.45 * z
    means = torch.stack([x, y, z], -1)
    log_s = torch.randn(n, 3, generator=g) * 0.5 + torch.log(torch.tensor(0.012)) + torch.log(z)[:, None] * 0.5
    log_s[:, 2] -= 1.5  # flat, surface-like
    scales = torch.exp(log_s)
    quats = torch.randn(n, 4, generator=g)
    opacities = torch.sigmoid(torch.randn(n, generator=g) * 2.0 + 0.5)
    sh = torch.randn(n, 16, 3, generator=g) * 0.2
    sh[:, 0] = torch.rand(n, 3, generator=g) * 2 - 1
    channels = torch.randn(n, 9, generator=g)
    return dict(means=means, quats=quats, scales=scales, opacities=opacities, sh=sh, channels=channels)


def make_camera(width: int, height: int) -> RenderCamera:
    f = 300.0 * width / 320.0
    K = torch.tensor([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])
    return RenderCamera(torch.eye(4), K, width, height)


def kernel_call(n: int, width: int, height: int, channels: int, layout: str = "interleaved") -> tuple[tuple, list[torch.Tensor]]:
    """Arguments of the cpu kernel's forward on the benchmark scene, and fixed random upstream gradients for its
    backward: color [3, H, W], channels [C - 3, H, W], alpha, depth, normal [3, H, W], plane distance, laid out as
    a loss on [H, W, C] outputs gives them ("interleaved", as in training) or "planar"."""
    scene, cam = make_scene(n), make_camera(width, height)
    extra = channels - 3
    inputs = (scene["means"], scene["quats"], scene["scales"], scene["opacities"], scene["sh"],
              scene["channels"][:, :extra].contiguous(), torch.zeros(3), cam.viewmat, cam.K, width, height,
              float(cam.near), float(cam.far), 3)  # fmt: skip
    g = torch.Generator().manual_seed(1)
    shapes = [(3, height, width), (extra, height, width), (height, width), (height, width), (3, height, width), (height, width)]
    upstream = [torch.randn(shape, generator=g) for shape in shapes]
    if layout == "interleaved":  # [H, W, C] memory seen as [C, H, W]
        upstream = [u.permute(1, 2, 0).contiguous().permute(2, 0, 1) if u.dim() == 3 else u for u in upstream]
    return inputs, upstream


def prepare_case(backend: str, scene: dict, camera: RenderCamera, channels: int) -> tuple[Callable, Callable]:
    """A forward (no grad) and a forward+backward of one case, each returning its wall time in ms."""
    params = {k: v.clone().requires_grad_() for k, v in scene.items()}
    extra = params["channels"][:, : channels - 3] if channels > 3 else None

    def forward():
        return rasterize(
            params["means"], params["quats"], params["scales"], params["opacities"], params["sh"], camera,
            channels=extra, sh_degree=3, backend=backend,
        )  # fmt: skip

    out = forward()
    names = ["color", "alpha", "depth", "normal", "plane_distance"] + (["channels"] if extra is not None else [])
    g = torch.Generator().manual_seed(1)
    # A fixed upstream gradient on every output ([H, W, C] contiguous, as a loss on the outputs gives), so every
    # gradient path runs and the time is the rasterizer's alone, not a loss's.
    upstream = {k: torch.randn(getattr(out, k).shape, generator=g) for k in names}

    def time_forward() -> float:
        with torch.no_grad():
            t0 = time.perf_counter()
            forward()
            return (time.perf_counter() - t0) * 1e3

    def time_forward_backward() -> tuple[float, float]:
        for p in params.values():
            p.grad = None
        t0, c0 = time.perf_counter(), time.process_time()
        o = forward()
        torch.autograd.backward([getattr(o, k) for k in names], [upstream[k] for k in names])
        return (time.perf_counter() - t0) * 1e3, (time.process_time() - c0) * 1e3

    return time_forward, time_forward_backward


def time_cases(
    cases: list[tuple[Callable, Callable]], runs: int, warmup: int, rounds: int
) -> list[tuple[float, float, float]]:
    """Median forward, forward+backward and forward+backward CPU ms of each case over `runs` timed pairs of calls,
    in `rounds` rounds over the cases; `warmup` untimed pairs before the first round, one before each later one."""
    times: list[list[list[float]]] = [[[], [], []] for _ in cases]
    for r in range(rounds):
        per_round = runs // rounds + (r < runs % rounds)
        for (fwd, fwdbwd), t in zip(cases, times):
            for i in range((warmup if r == 0 else 1) + per_round):
                f = fwd()
                wall, cpu = fwdbwd()
                if i >= (warmup if r == 0 else 1):
                    t[0].append(f), t[1].append(wall), t[2].append(cpu)
    return [tuple(round(statistics.median(v), 2) for v in t) for t in times]  # type: ignore[misc]


def main(argv: list[str] | None = None) -> int:
    keep_freed_memory()  # as the langsurf command does
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, nargs="+", default=[10_000, 30_000, 100_000])
    ap.add_argument("--size", nargs="+", default=["320x240", "640x480"])
    ap.add_argument("--channels", type=int, nargs="+", default=[3, 12])
    ap.add_argument("--backends", nargs="+", default=["cpu", "torch"])
    ap.add_argument("--runs", type=int, default=11)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--rounds", type=int, default=3, help="rounds over the cpu cases (the runs split between them)")
    ap.add_argument("--torch-max-n", type=int, default=30_000, help="time the torch reference only up to this N")
    ap.add_argument("--torch-sizes", nargs="+", default=["320x240"], help="sizes at which the reference is timed")
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's choice)")
    ap.add_argument("--json", action="store_true", help="print the rows as one JSON list on the last line")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)

    print(f"{cpu_description()}  threads={torch.get_num_threads()}  runs={args.runs} (median) in {args.rounds} rounds"
          f"  warmup={args.warmup}", file=sys.stderr)  # fmt: skip
    keys, cases, torch_keys = [], [], []
    for n in args.n:
        scene = make_scene(n)
        for size in args.size:
            w, h = (int(v) for v in size.split("x"))
            for c in args.channels:
                for be in args.backends:
                    key = (be, n, w, h, c)
                    if be == "torch":
                        if n <= args.torch_max_n and size in args.torch_sizes:
                            torch_keys.append(key)
                        continue
                    keys.append(key)
                    cases.append(prepare_case(be, scene, make_camera(w, h), c))
    results = dict(zip(keys, time_cases(cases, args.runs, args.warmup, max(1, min(args.rounds, args.runs)))))
    del cases
    for key in torch_keys:  # slow: a few runs each, after the others
        _, n, w, h, c = key
        results[key] = time_cases([prepare_case("torch", make_scene(n), make_camera(w, h), c)], 3, 1, 1)[0]

    rows = []
    print(f"{'backend':8} {'N':>7} {'size':>8} {'C':>3} {'forward ms':>11} {'fwd+bwd ms':>11} {'fwd+bwd CPU ms':>15}")
    for key in sorted(results, key=lambda k: (k[1], k[2], k[4], k[0] == "torch")):
        be, n, w, h, c = key
        fwd, fwdbwd, cpu_ms = results[key]
        rows.append(dict(backend=be, n=n, width=w, height=h, channels=c, forward_ms=fwd, forward_backward_ms=fwdbwd))
        print(f"{be:8} {n:>7} {f'{w}x{h}':>8} {c:>3} {fwd:>11.2f} {fwdbwd:>11.2f} {cpu_ms:>15.2f}")
        if be == "torch":
            for other in (k for k in results if k[0] != "torch" and k[1:] == key[1:]):
                f, fb, _ = results[other]
                print(f"  {other[0]} vs torch: forward x{fwd / f:.0f}, fwd+bwd x{fwdbwd / fb:.0f}")
    if args.json:
        print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
