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
every gradient path runs, and no loss is timed. Times are medians over --runs after --warmup runs; the
machine is shared, so they are noisy.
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


def time_case(backend: str, scene: dict, camera: RenderCamera, channels: int, runs: int, warmup: int) -> dict:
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

    fwd, fwdbwd, cpu = [], [], []
    for i in range(warmup + runs):
        with torch.no_grad():
            t0 = time.perf_counter()
            forward()
            t1 = time.perf_counter()
        for p in params.values():
            p.grad = None
        t2, c2 = time.perf_counter(), time.process_time()
        o = forward()
        torch.autograd.backward([getattr(o, k) for k in names], [upstream[k] for k in names])
        t3, c3 = time.perf_counter(), time.process_time()
        if i >= warmup:
            fwd.append((t1 - t0) * 1e3)
            fwdbwd.append((t3 - t2) * 1e3)
            cpu.append((c3 - c2) * 1e3)
    return dict(
        backend=backend,
        n=int(scene["means"].shape[0]),
        width=camera.width,
        height=camera.height,
        channels=channels,
        forward_ms=round(statistics.median(fwd), 2),
        forward_backward_ms=round(statistics.median(fwdbwd), 2),
    ), round(statistics.median(cpu), 2)


def main(argv: list[str] | None = None) -> int:
    keep_freed_memory()  # as the langsurf command does
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, nargs="+", default=[10_000, 30_000, 100_000])
    ap.add_argument("--size", nargs="+", default=["320x240", "640x480"])
    ap.add_argument("--channels", type=int, nargs="+", default=[3, 12])
    ap.add_argument("--backends", nargs="+", default=["cpu", "torch"])
    ap.add_argument("--runs", type=int, default=11)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--torch-max-n", type=int, default=30_000, help="time the torch reference only up to this N")
    ap.add_argument("--torch-sizes", nargs="+", default=["320x240"], help="sizes at which the reference is timed")
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's choice)")
    ap.add_argument("--json", action="store_true", help="print the rows as one JSON list on the last line")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)

    rows = []
    print(f"{cpu_description()}  threads={torch.get_num_threads()}  runs={args.runs} (median)  warmup={args.warmup}",
          file=sys.stderr)  # fmt: skip
    header = f"{'backend':8} {'N':>7} {'size':>8} {'C':>3} {'forward ms':>11} {'fwd+bwd ms':>11} {'fwd+bwd CPU ms':>15}"
    print(header)
    for n in args.n:
        scene = make_scene(n)
        for size in args.size:
            w, h = (int(v) for v in size.split("x"))
            cam = make_camera(w, h)
            for c in args.channels:
                base = None
                for be in args.backends:
                    if be == "torch" and (n > args.torch_max_n or size not in args.torch_sizes):
                        continue
                    runs, warm = (3, 1) if be == "torch" else (args.runs, args.warmup)
                    row, cpu_ms = time_case(be, scene, cam, c, runs, warm)
                    rows.append(row)
                    if be == "torch":
                        base = row
                    print(
                        f"{be:8} {n:>7} {size:>8} {c:>3} {row['forward_ms']:>11.2f} {row['forward_backward_ms']:>11.2f}"
                        f" {cpu_ms:>15.2f}",
                        flush=True,
                    )
                if base is not None:
                    for row in rows:
                        if row["backend"] != "torch" and (row["n"], row["width"], row["channels"]) == (n, w, c):
                            print(f"  {row['backend']} vs torch: forward x{base['forward_ms'] / row['forward_ms']:.0f}, "
                                  f"fwd+bwd x{base['forward_backward_ms'] / row['forward_backward_ms']:.0f}")
    if args.json:
        print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
