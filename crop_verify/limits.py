"""Every limit on input, defined once: how large a file each reader takes, and the ranges of options and fields that
would otherwise take unbounded memory or time. Readers and option checks name the limit in their one-line error.

Light on purpose (no numpy, no torch): the CLI reads it while parsing its options.
"""

from __future__ import annotations

MAX_TEXT_BYTES = 64 * 2**20
"""Configs (TOML, JSON), the documents of run and runs dirs, CSV files (metrics, instance lists, results) and
VNN-LIB queries: the largest of them in practice is a few MB."""
MAX_DATA_BYTES = 2 * 2**30
"""Property sets, results documents, checkpoints and ONNX models: protobuf's own limit for a model, and about a
million CROP properties (a 1M-step run's archive is tens of MB)."""

MAX_SEED = 2**63 - 1
"""Seeds are in [0, MAX_SEED]: numpy refuses negative seeds, torch's generators take 64 bits."""
MAX_SEEDS = 10_000
"""Seeds of one experiment (``seeds = N`` makes N runs per method and env)."""
MAX_SAMPLES = 10**8
"""Uniform points per property for a sampled estimate (minutes of forward passes per property at this count)."""
MAX_CHECK_POINTS = 100_000
"""Random points per property box in the onnxruntime cross-check."""
MAX_SECONDS = 10**7
"""Time limits in seconds (about 116 days): finite, so that deadlines and timers stay numbers."""
MAX_EPISODES = 10**6
"""Evaluation episodes of one call."""

MAX_ENVS = 1024
"""Environments one trainer steps at once (each its own physics space)."""
MAX_ROLLOUT = 2**20
"""Steps of one rollout (``num_envs * num_steps``): the trainer holds every observation of it."""
MAX_UNITS = 4096
"""Units of one hidden layer (as many as the verifier takes inputs), and at most ``MAX_LAYERS`` layers."""
MAX_LAYERS = 64

MAX_SPEC_NUMBERS = 10**7
"""Numbers one specification may expand to, checked before they are built: the coefficients of a property's unsafe
region (clauses x constraints x outputs: forbidden actions over many outputs expand multiplicatively), and the
terms of a VNN-LIB query's disjunctive form (clauses x their length) and of its input boxes (boxes x inputs)."""
MAX_NESTING = 100
"""Levels of nesting in a VNN-LIB query's parentheses or a property's provenance (the competition's files nest 4 or
5 deep); deeper input would exhaust the reader's stack."""


def size_text(limit: int) -> str:
    """A byte count as the limit is written in messages: ``64 MiB``, ``4 GiB``."""
    for unit, scale in (("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if limit >= scale and limit % scale == 0:
            return f"{limit // scale} {unit}"
    return f"{limit} bytes"
