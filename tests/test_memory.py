"""keep_freed_memory: the verifier's batches reuse freed heap memory instead of faulting in fresh pages."""

import platform
import subprocess
import sys

import pytest

from crop_verify.memory import keep_freed_memory

CHILD = """
import resource, sys
import numpy as np
from crop_verify.memory import keep_freed_memory
tuned = sys.argv[1] == "tuned" and keep_freed_memory()
def rounds(n):
    for _ in range(n):  # two 16 MB blocks: freed together at the heap's top, past glibc's default trim threshold
        a = np.ones(2 << 20)
        b = np.ones(2 << 20)
        del a, b
rounds(3)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
rounds(20)
print(tuned, (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 20)
"""


def _faults_per_round(mode: str) -> tuple[bool, float]:
    out = subprocess.run([sys.executable, "-c", CHILD, mode], check=True, capture_output=True, text=True).stdout
    tuned, faults = out.split()
    return tuned == "True", float(faults)


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_freed_blocks_are_reused_instead_of_faulted_in_again():
    """The verifier's pattern in small: blocks of tens of MB freed and allocated again at the same sizes. By default
    glibc hands them back to the kernel and faults them in again each round (measured: 1,006 minor faults per round);
    with the thresholds raised they stay in the heap (0). (The verifier itself faults in few pages either way
    since its bound and half-space passes stopped building large temporaries: 1.5-1.6 per box by default on the
    shipped ppo_crop_fixed policy, 2026-12-22, against 107-138 before.)"""
    tuned, with_tuning = _faults_per_round("tuned")
    if not tuned:
        pytest.skip("this libc has no mallopt (e.g. musl)")
    _, default = _faults_per_round("default")
    assert default > 100 and with_tuning < 0.1 * default


def test_glibc_takes_both_thresholds():
    if platform.libc_ver()[0] != "glibc":
        pytest.skip("not glibc")
    assert keep_freed_memory() is True
