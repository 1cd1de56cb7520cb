"""The floating-point facts every bound's rounding margin is built from (docs/verifier.md, "Soundness")."""

from __future__ import annotations

import torch

UNIT = 2.0 ** -53
"""Unit roundoff of float64, the verifier's own arithmetic."""
DTYPE = torch.float64


def gamma(n: int, unit: float = UNIT) -> float:
    """Higham's ``gamma_n = n u / (1 - n u)``: bounds the relative error of an n-term inner product in the arithmetic
    of unit roundoff ``u``."""
    return n * unit / (1 - n * unit)
