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


def outward_float32(lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Float64 bounds ``lo <= hi`` stored as float32, each rounded outwards (down, up) so that they stay sound: half
    the memory for the pre-activation bounds a branch-and-bound child inherits."""
    lo32, hi32 = lo.to(torch.float32), hi.to(torch.float32)
    lo32 = torch.where(lo32.to(DTYPE) > lo, torch.nextafter(lo32, torch.tensor(-torch.inf)), lo32)
    hi32 = torch.where(hi32.to(DTYPE) < hi, torch.nextafter(hi32, torch.tensor(torch.inf)), hi32)
    return lo32, hi32
