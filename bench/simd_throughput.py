"""What one core of this machine does per second: the bound under the cpu rasterizer's tile phases.

    .venv/bin/python bench/simd_throughput.py [--json]

Compiles a small C program with the compiler and flags the rasterizer kernel uses (g++ -O2 -march=native) and
times, on one thread:
- a chain of dependent 1-cycle integer adds: the clock the core runs at, in GHz;
- fused multiply-adds on 10 independent chains (enough to hide the FMA latency), for 512-bit (16 floats, where
  the CPU has AVX-512), 256-bit (8 floats, AVX2) and scalar floats: ns per instruction and float FMAs per ns.
The tile phases of the rasterizer run about 50 (forward) to 100 (backward, C = 12) vector instructions per
Gaussian and 4x4 pixel block, so ns per 512-bit instruction times those counts is the floor of their time.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

SOURCE = r"""
#include <stdio.h>
#include <time.h>
#include <immintrin.h>
static double now(void) { struct timespec t; clock_gettime(CLOCK_MONOTONIC, &t); return t.tv_sec + t.tv_nsec * 1e-9; }
#define N 100000000L
/* 10 independent chains in 10 named registers (an array would live in memory: a store-to-load round trip per
   FMA). The empty volatile asm keeps each value in a register and every chain alive. */
#define TEN(X) X(0) X(1) X(2) X(3) X(4) X(5) X(6) X(7) X(8) X(9)
#define BENCH(NAME, FIRST)                                                                  \
  {                                                                                        \
    TEN(DECL)                                                                              \
    double t0 = now();                                                                     \
    for (long i = 0; i < N / 10; i++) { TEN(STEP) }                                        \
    double t1 = now();                                                                     \
    printf(NAME " %.4f %f\n", (t1 - t0) / N * 1e9, (double)FIRST(v0 + v9));                \
  }
int main(void) {
  long x = 0;
  double t0 = now();
  for (long i = 0; i < N; i++) __asm__ volatile("add $1, %0" : "+r"(x));
  printf("clock %.3f\n", N / (now() - t0) / 1e9);
#define DECL(k) float v##k = 1.0f + k * 1e-3f;
#define STEP(k) v##k = __builtin_fmaf(v##k, 0.999999f, 1e-7f); __asm__ volatile("" : "+x"(v##k));
#define SCALAR(v) (v)
  BENCH("scalar", SCALAR)
#undef DECL
#undef STEP
#if defined(__AVX2__) && defined(__FMA__)
#define DECL(k) __m256 v##k = _mm256_set1_ps(1.0f + k * 1e-3f);
#define STEP(k) v##k = _mm256_fmadd_ps(v##k, m8, c8); __asm__ volatile("" : "+x"(v##k));
  const __m256 m8 = _mm256_set1_ps(0.999999f), c8 = _mm256_set1_ps(1e-7f);
  BENCH("256-bit", _mm256_cvtss_f32)
#undef DECL
#undef STEP
#endif
#if defined(__AVX512F__)
#define DECL(k) __m512 v##k = _mm512_set1_ps(1.0f + k * 1e-3f);
#define STEP(k) v##k = _mm512_fmadd_ps(v##k, m16, c16); __asm__ volatile("" : "+v"(v##k));
  const __m512 m16 = _mm512_set1_ps(0.999999f), c16 = _mm512_set1_ps(1e-7f);
  BENCH("512-bit", _mm512_cvtss_f32)
#endif
  return 0;
}
"""
LANES = {"scalar": 1, "256-bit": 8, "512-bit": 16}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true", help="print the rows as one JSON object on the last line")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        src, exe = Path(tmp) / "simd.c", Path(tmp) / "simd"
        src.write_text(SOURCE)
        build = subprocess.run(["g++", "-x", "c", "-O2", "-march=native", str(src), "-o", str(exe)], capture_output=True, text=True)
        if build.returncode != 0:
            print(f"simd_throughput: g++ failed: {build.stderr.strip().splitlines()[-1:]}", file=sys.stderr)
            return 2
        out = subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout
    values = {line.split()[0]: float(line.split()[1]) for line in out.splitlines()}
    clock = values.pop("clock")
    print(f"clock (dependent integer adds): {clock:.2f} GHz")
    print(f"{'FMA':8} {'ns/instr':>9} {'cycles/instr':>13} {'float FMAs/ns':>14}")
    for kind, ns in values.items():
        print(f"{kind:8} {ns:>9.3f} {ns * clock:>13.2f} {LANES[kind] / ns:>14.1f}")
    if args.json:
        print(json.dumps({"clock_ghz": clock, "ns_per_fma": values}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
