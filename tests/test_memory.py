"""keep_freed_memory: the verifier's batches reuse freed heap memory instead of faulting in fresh pages."""

import platform
import subprocess
import sys
from pathlib import Path

import pytest

from crop_verify.memory import keep_freed_memory

MODEL = Path(__file__).resolve().parents[1] / "models" / "ppo_crop_fixed.onnx"
CHILD = """
import resource, sys
from crop_verify.memory import keep_freed_memory
from crop_verify.onnx_io import load_onnx
from crop_verify.properties import load_properties
from crop_verify.verify import VerifyOptions, verify_properties
tuned = sys.argv[1] == "tuned" and keep_freed_memory()
net = load_onnx(sys.argv[2])
prop = next(p for p in load_properties("hardcoded") if p.name == "P_right")  # stays open: full batches
verify_properties(net, [prop], VerifyOptions(time_limit=1.0))  # grows the heap to the run's working size
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
result = verify_properties(net, [prop], VerifyOptions(time_limit=2.0))[0]
print(tuned, (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / result.boxes)
"""


def _faults_per_box(mode: str) -> tuple[bool, float]:
    out = subprocess.run([sys.executable, "-c", CHILD, mode, str(MODEL)], check=True, capture_output=True,
                         text=True).stdout
    tuned, faults = out.split()
    return tuned == "True", float(faults)


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_the_verifier_faults_in_fewer_pages_per_box():
    tuned, with_tuning = _faults_per_box("tuned")
    if not tuned:
        pytest.skip("this libc has no mallopt (e.g. musl)")
    _, default = _faults_per_box("default")
    # measured on this shipped policy, after a 1 s warm-up: 107-138 minor page faults per box by default, 0.2-0.5
    # with the thresholds raised
    assert with_tuning < 0.1 * default


def test_glibc_takes_both_thresholds():
    if platform.libc_ver()[0] != "glibc":
        pytest.skip("not glibc")
    assert keep_freed_memory() is True
