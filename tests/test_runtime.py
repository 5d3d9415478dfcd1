"""Process settings of langsurf commands."""

from __future__ import annotations

import subprocess
import sys

import pytest

SCRIPT = """
import resource, sys
from langsurf.runtime import keep_freed_memory
if sys.argv[1] == "on":
    assert keep_freed_memory()
import numpy as np
for _ in range(3):  # warm up: the first allocations fault either way
    np.ones(48 << 20, dtype=np.uint8)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(10):
    # 48 MB allocated and freed again, like a training step's buffers at full resolution: above glibc's
    # largest automatic mmap threshold (32 MB), so by default every allocation is a fresh mmap.
    np.ones(48 << 20, dtype=np.uint8)
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc malloc settings")
def test_keep_freed_memory_stops_page_faults_on_reallocation() -> None:
    faults = {}
    for mode in ("off", "on"):
        out = subprocess.run([sys.executable, "-c", SCRIPT, mode], capture_output=True, text=True, check=True)
        faults[mode] = int(out.stdout.strip())
    # 10 x 48 MB of fresh pages: thousands of faults without it (fewer with huge pages); none with it.
    assert faults["off"] > 1000, faults
    assert faults["on"] < faults["off"] / 20, faults
