"""Shared test helpers: results built from the real classes, never hand-made look-alikes."""

from __future__ import annotations

import sys

from crop_verify.runtime import configure_process

# The process settings every command makes (one torch thread, freed memory kept), before anything imports torch: the
# tests' tensors are small, and two OpenMP threads on a machine whose other core is busy wait on each other (the fast
# loop's time doubled beside one training run).
configure_process()

import pytest  # noqa: E402
from hypothesis import settings  # noqa: E402

from crop_verify.registry import Status, Stop  # noqa: E402
from crop_verify.verify import VerificationResult  # noqa: E402

# pytest caches its assertion-rewritten test modules only where bytecode may be written: with PYTHONDONTWRITEBYTECODE
# set (as on the development machine) every run parsed and rewrote every test module again, 8 of the fast loop's 30 s.
sys.dont_write_bytecode = False


def make_result(name: str, lower_pct: float, upper_pct: float, status: str = Status.BOUNDED, stop: str = Stop.TIME,
                boxes: int = 10, seconds: float = 1.5, bounds: str = "crown") -> VerificationResult:
    """A ``VerificationResult`` with the given interval and plain defaults for the rest."""
    return VerificationResult(name, lower_pct, upper_pct, Status(status), Stop(stop), boxes, seconds, bounds)


@pytest.fixture
def verification_result():
    """``make_result`` as a fixture."""
    return make_result


# Property tests draw the same examples on every run and every machine (a fresh clone has no example database):
# a failure is reproducible, never a draw of the day.
settings.register_profile("deterministic", derandomize=True, database=None)
settings.load_profile("deterministic")
