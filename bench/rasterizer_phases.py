"""Where the cpu rasterizer's time goes: the kernel's own per-phase times, per thread count, and the speed-up.

    .venv/bin/python bench/rasterizer_phases.py                       # 30k Gaussians, 320x240, C = 12, 1 and 2 threads
    .venv/bin/python bench/rasterizer_phases.py --n 100000 --threads 1 2 --runs 40

Each thread count runs in its own process with LANGSURF_RASTER_PROFILE=1, so the kernel prints the time of each
phase (forward: project, sort, bin, raster; backward: setup, raster, project) to stderr on every call; the table
gives their medians over --runs calls after --warmup, their sum ("phases") and the wall time of the whole call
from Python ("call"; the difference is argument checks, output allocation and pybind). The calls go straight to
the kernel with the scene and upstream gradients of bench/rasterizer.py's kernel_call (interleaved, as training
gives them). A phase that does not speed up with threads is serial (sort) or bound by memory, not arithmetic.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import time
from pathlib import Path

LINE = re.compile(r"\[langsurf raster (forward|backward|call)\](.*)")
LAP = re.compile(r" (\S+) ([\d.]+) ms")


def worker(n: int, size: str, channels: int, calls: int, threads: int) -> None:
    """Forward and backward `calls` times; the kernel prints the phase times."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from rasterizer import kernel_call  # first: it sets OMP_WAIT_POLICY before torch loads
    import torch

    from langsurf.runtime import keep_freed_memory
    from langsurf.splat import kernels

    keep_freed_memory()
    torch.set_num_threads(threads)
    kernel = kernels.extension("rasterize.cpp")
    inputs, upstream = kernel_call(n, *map(int, size.split("x")), channels)
    for _ in range(calls):
        t0 = time.perf_counter()
        _, out = kernel.forward(*inputs)
        t1 = time.perf_counter()
        kernel.backward(*inputs, *out[8:], upstream)
        t2 = time.perf_counter()
        print(f"[langsurf raster call] forward {(t1 - t0) * 1e3:.3f} ms backward {(t2 - t1) * 1e3:.3f} ms", file=sys.stderr)


def phase_medians(args: argparse.Namespace, threads: int) -> dict[tuple[str, str], float]:
    """{(pass, phase): median ms} from a worker process with `threads` threads."""
    env = dict(os.environ, LANGSURF_RASTER_PROFILE="1")
    cmd = [sys.executable, __file__, "--worker", "--n", str(args.n), "--size", args.size, "--channels", str(args.channels),
           "--runs", str(args.warmup + args.runs), "--threads", str(threads)]  # fmt: skip
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        sys.exit(f"error: the worker with {threads} thread(s) failed:\n{done.stderr[-2000:]}")
    laps: dict[tuple[str, str], list[float]] = {}
    seen = {"forward": 0, "backward": 0, "call": 0}
    for line in done.stderr.splitlines():
        m = LINE.match(line)
        if not m:
            continue
        seen[m.group(1)] += 1
        if seen[m.group(1)] <= args.warmup:
            continue
        for phase, ms in LAP.findall(m.group(2)):
            laps.setdefault((m.group(1), phase), []).append(float(ms))
    return {key: statistics.median(v) for key, v in laps.items()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=30_000)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--channels", type=int, default=12, help="blended channels, RGB included (3 or more)")
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        worker(args.n, args.size, args.channels, args.runs, args.threads[0])
        return 0
    results = {t: phase_medians(args, t) for t in args.threads}
    phases = [key for key in results[args.threads[0]] if key[0] != "call"]
    first = args.threads[0]
    print(f"N={args.n}  {args.size}  C={args.channels}  median of {args.runs} calls, ms per phase")
    print(f"{'phase':18}" + "".join(f"{f'{t} thr':>9}" for t in args.threads)
          + "".join(f"{f'x{t}/{first}':>8}" for t in args.threads[1:]))  # fmt: skip
    rows = [(f"{p} {ph}", [results[t].get((p, ph), float("nan")) for t in args.threads]) for p, ph in phases]
    for p in ("forward", "backward"):
        rows.append((f"{p} phases", [sum(v for (q, _), v in results[t].items() if q == p) for t in args.threads]))
        rows.append((f"{p} call", [results[t][("call", p)] for t in args.threads]))
    for name, times in rows:
        speedups = "".join(f"{times[0] / t:8.2f}" if t > 0 else f"{'':8}" for t in times[1:])
        print(f"{name:18}" + "".join(f"{t:9.3f}" for t in times) + speedups)
    return 0


if __name__ == "__main__":
    sys.exit(main())
