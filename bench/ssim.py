"""SSIM benchmark: forward and forward+backward time of the PyTorch SSIM and the fused cpu kernel (csrc/ssim.cpp).

    .venv/bin/python bench/ssim.py                           # 320x240 and 640x480, C = 3, both pred layouts
    .venv/bin/python bench/ssim.py --sizes 320x240 --runs 51 --fused-threads 2
    .venv/bin/python bench/ssim.py --json                    # rows as one JSON list on the last line

pred is a leaf [H, W, 3] in one of two layouts: "planar", a [3, H, W] buffer seen as [H, W, 3] (what the
rasterizer returns), or "interleaved" (a contiguous [H, W, 3]); target is always a contiguous [H, W, 3] photo,
as in training. "fwd" is SSIM with a gradient wanted (the fused forward then also stores its partials); "fwd+bwd"
adds `backward()` to pred. Times are medians over --runs after --warmup runs; the machine is shared, so they are
noisy. "fwd+bwd CPU ms" is the process CPU time of one forward+backward (all threads together).
--fused-threads: the fused kernel's thread count (default losses._FUSED_THREADS, what losses.ssim uses).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

# Before torch loads OpenMP: idle OpenMP threads must sleep, not spin (see bench/rasterizer.py).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

from langsurf.splat import kernels, losses  # noqa: E402

IMPLS = {"torch": losses._ssim_torch, "fused": losses._ssim_cpu}


def make_images(width: int, height: int, layout: str) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    target = torch.rand(height, width, 3, generator=g)
    pred = (target + 0.1 * torch.randn(height, width, 3, generator=g)).clamp(0, 1)
    if layout == "planar":
        pred = pred.permute(2, 0, 1).contiguous().permute(1, 2, 0)
    return pred.requires_grad_(), target


def timed(fn, runs: int, warmup: int) -> tuple[float, float]:
    """Median wall and process-CPU milliseconds of fn()."""
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(runs):
        w, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - w)
        cpu.append(time.process_time() - c)
    return statistics.median(wall) * 1e3, statistics.median(cpu) * 1e3


def bench(impl: str, width: int, height: int, layout: str, runs: int, warmup: int) -> dict:
    pred, target = make_images(width, height, layout)
    fn = IMPLS[impl]

    def forward() -> None:
        fn(pred, target)

    def forward_backward() -> None:
        pred.grad = None
        fn(pred, target).backward()

    fwd, _ = timed(forward, runs, warmup)
    both, both_cpu = timed(forward_backward, runs, warmup)
    size = f"{width}x{height}"
    return dict(impl=impl, size=size, layout=layout, fwd_ms=fwd, fwd_bwd_ms=both, fwd_bwd_cpu_ms=both_cpu)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="320x240,640x480", help="comma-separated WxH")
    parser.add_argument("--layouts", default="planar,interleaved", help="pred layouts: planar, interleaved")
    parser.add_argument("--impls", default="torch,fused")
    parser.add_argument("--runs", type=int, default=21)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--fused-threads", type=int, default=losses._FUSED_THREADS)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    impls = args.impls.split(",")
    if "fused" in impls and not kernels.available("ssim.cpp"):
        sys.exit("the fused cpu SSIM could not be built here")
    losses._FUSED_THREADS = args.fused_threads
    rows = []
    for size in args.sizes.split(","):
        width, height = (int(v) for v in size.split("x"))
        for layout in args.layouts.split(","):
            for impl in impls:
                rows.append(bench(impl, width, height, layout, args.runs, args.warmup))
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, fused threads {args.fused_threads}, "
          f"median of {args.runs} runs")
    print(f"{'size':>8}  {'layout':<11}  {'impl':<6}  {'fwd ms':>7}  {'fwd+bwd ms':>10}  {'fwd+bwd CPU ms':>14}")
    for r in rows:
        print(f"{r['size']:>8}  {r['layout']:<11}  {r['impl']:<6}  {r['fwd_ms']:7.2f}  {r['fwd_bwd_ms']:10.2f}  "
              f"{r['fwd_bwd_cpu_ms']:14.2f}")
    if args.json:
        print(json.dumps(rows))


if __name__ == "__main__":
    main()
