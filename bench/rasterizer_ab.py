"""A/B of two versions of the cpu rasterizer kernel, called alternately in one process.

    .venv/bin/python bench/rasterizer_ab.py HEAD~1 HEAD            # two git revisions of csrc/rasterize.cpp
    .venv/bin/python bench/rasterizer_ab.py HEAD /tmp/try.cpp --runs 80 --n 100000
    .venv/bin/python bench/rasterizer_ab.py HEAD HEAD               # the noise floor: the same code twice

This machine's speed drifts by 20% or more from minute to minute, so two runs of bench/rasterizer.py cannot tell
a 5% change from noise. Here both builds render the same scene (bench/rasterizer.py's) in turns, A then B, and
the ratio B/A is taken per pair of calls, so drifts slower than one call cancel. Calls go straight to the
kernel's forward and backward (no autograd, no input checks in Python); the upstream gradients are laid out as
a loss on the [H, W, C] outputs gives them (--layout interleaved), or planar.
Prints, per pass, the median and the 20th percentile of each build's times and of the ratios.
"""

from __future__ import annotations

import argparse
import hashlib
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch
from rasterizer import kernel_call

from langsurf.runtime import keep_freed_memory
from langsurf.splat.kernels import _cache_dir, _native_flags, cflags

KERNEL = "langsurf/splat/csrc/rasterize.cpp"


def source_text(spec: str) -> str:
    """A file's text, or the kernel's text at a git revision."""
    if Path(spec).is_file():
        return Path(spec).read_text()
    done = subprocess.run(["git", "show", f"{spec}:{KERNEL}"], capture_output=True, text=True, check=False)
    if done.returncode != 0:
        sys.exit(f"error: {spec!r} is neither a file nor a git revision with {KERNEL}")
    return done.stdout


def build(text: str):
    from torch.utils import cpp_extension

    key = hashlib.sha1(text.encode()).hexdigest()[:10]
    folder = _cache_dir() / f"ab_{key}"
    folder.mkdir(parents=True, exist_ok=True)
    src = folder / "rasterize.cpp"
    src.write_text(text)
    return cpp_extension.load(
        name=f"langsurf_raster_ab_{key}",
        sources=[str(src)],
        extra_cflags=cflags("rasterize.cpp", _native_flags()),  # a revision older than the -D constants ignores them
        extra_ldflags=["-pthread"],
        build_directory=str(folder),
    )


def quantile20(xs: list[float]) -> float:
    return sorted(xs)[len(xs) // 5]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("a", help="a file or a git revision")
    ap.add_argument("b", help="a file or a git revision")
    ap.add_argument("--n", type=int, default=30_000)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--channels", type=int, default=12, help="blended channels, RGB included (3 or more)")
    ap.add_argument("--runs", type=int, default=60)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--layout", choices=("interleaved", "planar"), default="interleaved",
                    help="upstream gradients as a loss on the [H, W, C] outputs gives them (interleaved), or planar")
    args = ap.parse_args()
    keep_freed_memory()
    if args.threads:
        torch.set_num_threads(args.threads)
    kernels = [build(source_text(args.a)), build(source_text(args.b))]

    width, height = map(int, args.size.split("x"))
    inputs, upstream = kernel_call(args.n, width, height, args.channels, args.layout)

    times: dict[tuple[int, str], list[float]] = {(i, p): [] for i in range(2) for p in ("forward", "backward")}
    for run in range(args.warmup + args.runs):
        for i, kernel in enumerate(kernels):
            t0 = time.perf_counter()
            _, out = kernel.forward(*inputs)
            t1 = time.perf_counter()
            kernel.backward(*inputs, *out[8:], upstream)
            t2 = time.perf_counter()
            if run >= args.warmup:
                times[(i, "forward")].append((t1 - t0) * 1e3)
                times[(i, "backward")].append((t2 - t1) * 1e3)

    print(f"threads={torch.get_num_threads()}  N={args.n}  {args.size}  C={args.channels}  {args.runs} pairs of calls")
    print(f"{'pass':9} {'A median':>9} {'A p20':>7} {'B median':>9} {'B p20':>7} {'B/A median':>11} {'B/A p20':>8}")
    for p in ("forward", "backward"):
        a, b = times[(0, p)], times[(1, p)]
        ratios = [y / x for x, y in zip(a, b)]
        print(f"{p:9} {statistics.median(a):9.2f} {quantile20(a):7.2f} {statistics.median(b):9.2f} {quantile20(b):7.2f}"
              f" {statistics.median(ratios):11.3f} {quantile20(ratios):8.3f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
