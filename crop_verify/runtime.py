"""The settings every console command and experiment step makes for its own process, once, at start.

Made per process, never per call: ``vnncomp batch`` answers instances on several threads of one process, where a
verifier that set torch's (process-wide) thread count for each call and restored it afterwards would race.
"""

from __future__ import annotations

import os
from collections.abc import MutableMapping

from crop_verify.memory import keep_freed_memory

THREADS = 1
"""torch intra-op threads of a command: on a busy shared CPU torch's OpenMP threads wait on each other (measured:
30x fewer boxes per second in the CLI), while a second thread gains under 1.5x on a quiet machine. A user's own
``OMP_NUM_THREADS`` is kept."""


def configure_process(environ: MutableMapping[str, str] = os.environ) -> None:
    """One torch thread unless the environment asks otherwise (torch reads ``OMP_NUM_THREADS`` when imported: call
    this before; the commands import torch only when they need it), and freed memory kept for reuse (``memory``)."""
    environ.setdefault("OMP_NUM_THREADS", str(THREADS))
    keep_freed_memory()
