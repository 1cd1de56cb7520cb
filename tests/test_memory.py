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
from crop_verify.network import random_network
from crop_verify.properties import Property
from crop_verify.verify import VerifyOptions, verify_properties
tuned = sys.argv[1] == "tuned" and keep_freed_memory()
net = random_network((23, 64, 64, 6), seed=0)
prop = Property("p", np.zeros(23), np.ones(23), forbidden_actions=(0, 1, 2))
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
result = verify_properties(net, [prop], VerifyOptions(time_limit=2.0))[0]
print(tuned, (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / result.boxes)
"""


def _faults_per_box(mode: str) -> tuple[bool, float]:
    out = subprocess.run([sys.executable, "-c", CHILD, mode], check=True, capture_output=True, text=True).stdout
    tuned, faults = out.split()
    return tuned == "True", float(faults)


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_the_verifier_faults_in_fewer_pages_per_box():
    tuned, with_tuning = _faults_per_box("tuned")
    if not tuned:
        pytest.skip("this libc has no mallopt (e.g. musl)")
    _, default = _faults_per_box("default")
    # measured: about 290 minor page faults per box by default, 100 with the thresholds raised (2 s runs; the first
    # batches still fault in the heap they grow)
    assert with_tuning < 0.6 * default


def test_glibc_takes_both_thresholds():
    if platform.libc_ver()[0] != "glibc":
        pytest.skip("not glibc")
    assert keep_freed_memory() is True
