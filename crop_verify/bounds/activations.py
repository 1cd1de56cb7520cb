"""One object per bounded element-wise activation (auto_LiRPA's "one object per bounded operator"): its value, sound
interval bounds, linear relaxation, which neurons it relaxes inexactly, its slope bound and what its lines add to
the rounding margins. The bound rules ask the object; nothing else names an activation.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from crop_verify.bounds.rounding import UNIT

Relaxation = tuple[Tensor, Tensor, Tensor, Tensor | None]
"""Linear bounds ``a_l z + b_l <= act(z) <= a_u z + b_u`` on [lo, hi] as ``(a_l, a_u, b_u, b_l)``; ``b_l`` is None
when the lower line goes through 0 (ReLU)."""


SMOOTH_ULPS = 64
"""Units of roundoff charged to a tanh/sigmoid value or a line through it: torch's float64 tanh is within a few, the
line a few more operations; 64 is a wide safety factor at no measurable cost (1e-14 of values of order 1)."""


def smooth_error(lo: Tensor, hi: Tensor) -> Tensor:
    """A bound on the float64 error of tanh/sigmoid values and of lines through them on [lo, hi] (values are at most
    1 in magnitude, slopes at most 1): ``SMOOTH_ULPS`` units of roundoff of ``1 + |lo| + |hi|``."""
    return SMOOTH_ULPS * UNIT * (1 + lo.abs() + hi.abs())


class Activation:
    """A monotone element-wise activation as the bound rules see it."""

    name: str
    max_slope: float
    piecewise_linear: bool
    intercept_scale: float
    """The magnitude a relaxation's intercepts add per neuron to a CROWN coefficient's rounding margin."""

    def value(self, z: Tensor) -> Tensor:
        raise NotImplementedError

    def interval(self, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
        """Sound bounds of ``act(z)`` for ``lo <= z <= hi``."""
        raise NotImplementedError

    def relaxation(self, lo: Tensor, hi: Tensor) -> Relaxation:
        raise NotImplementedError

    def inexact(self, lo: Tensor, hi: Tensor) -> Tensor:
        """Neurons whose relaxation on [lo, hi] is not exact (bool, like ``lo``)."""
        raise NotImplementedError

    def slope_bound(self, hi: Tensor) -> Tensor:
        """An upper bound of ``act'`` on a neuron whose pre-activation is at most ``hi``."""
        return torch.full_like(hi, self.max_slope)


class ReLU(Activation):
    name, max_slope, piecewise_linear, intercept_scale = "relu", 1.0, True, 0.0

    def value(self, z: Tensor) -> Tensor:
        return z.clamp(min=0)

    def interval(self, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
        return lo.clamp(min=0), hi.clamp(min=0)

    def relaxation(self, lo: Tensor, hi: Tensor) -> Relaxation:
        """Adaptive lower slope (1 iff hi >= -lo) through 0, the chord above; exact where stable."""
        unstable = (lo < 0) & (hi > 0)
        alpha = (hi + lo >= 0).to(lo.dtype)
        s = torch.where(unstable, hi / torch.where(unstable, hi - lo, 1.0), (lo >= 0).to(lo.dtype))
        return alpha, s, torch.where(unstable, -s * lo, 0.0), None

    def inexact(self, lo: Tensor, hi: Tensor) -> Tensor:
        return (lo < 0) & (hi > 0)

    def slope_bound(self, hi: Tensor) -> Tensor:
        return (hi > 0).to(hi.dtype)  # a dead ReLU passes nothing


@dataclass(frozen=True)
class Smooth(Activation):
    """Tanh and sigmoid: convex below 0, concave above, slope largest at 0."""

    name: str
    f: Callable[[Tensor], Tensor]
    df: Callable[[Tensor], Tensor]
    max_slope: float
    piecewise_linear = False
    intercept_scale = 2.0  # the lines' intercepts carry values up to 1

    def value(self, z: Tensor) -> Tensor:
        return self.f(z)

    def interval(self, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
        return self.f(lo) - smooth_error(lo, lo), self.f(hi) + smooth_error(hi, hi)

    def relaxation(self, lo: Tensor, hi: Tensor) -> Relaxation:
        """On a concave piece the chord below and the tangent at the midpoint above, on a convex piece the reverse;
        across 0 two parallel lines of the smallest slope on the interval (an endpoint's), through ``(lo, act(lo))``
        and ``(hi, act(hi))``: valid since ``act(z) - m z`` is non-decreasing. Widened by ``smooth_error``, so they
        hold in float64 as computed."""
        f, df = self.f, self.df
        f_lo, f_hi = f(lo), f(hi)
        span = hi - lo
        chord = torch.where(span > 0, (f_hi - f_lo) / torch.where(span > 0, span, 1.0), df(lo))
        mid = (lo + hi) / 2
        tangent = df(mid)
        tangent_b = f(mid) - tangent * mid
        chord_b = f_lo - chord * lo
        low_m = torch.minimum(df(lo), df(hi))
        concave, convex = lo >= 0, hi <= 0
        a_l = torch.where(concave, chord, torch.where(convex, tangent, low_m))
        b_l = torch.where(concave, chord_b, torch.where(convex, tangent_b, f_lo - low_m * lo))
        a_u = torch.where(concave, tangent, torch.where(convex, chord, low_m))
        b_u = torch.where(concave, tangent_b, torch.where(convex, chord_b, f_hi - low_m * hi))
        err = smooth_error(lo, hi)
        return a_l, a_u, b_u + err, b_l - err

    def inexact(self, lo: Tensor, hi: Tensor) -> Tensor:
        return torch.ones_like(lo, dtype=torch.bool)


ACTIVATIONS: dict[str, Activation] = {
    "relu": ReLU(),
    "tanh": Smooth("tanh", torch.tanh, lambda z: 1 - torch.tanh(z) ** 2, 1.0),
    "sigmoid": Smooth("sigmoid", torch.sigmoid, lambda z: torch.sigmoid(z) * (1 - torch.sigmoid(z)), 0.25),
}
"""By the names of ``network.ACTIVATIONS``."""


def relaxation(lo: Tensor, hi: Tensor, kind: str = "relu") -> Relaxation:
    """The linear relaxation of activation ``kind`` on [lo, hi] (``Activation.relaxation``)."""
    return ACTIVATIONS[kind].relaxation(lo, hi)


def relaxation_gap(relax: Relaxation, lo: Tensor, hi: Tensor) -> Tensor:
    """The largest distance between the upper and lower lines on [lo, hi] (0 where the relaxation is exact)."""
    a_l, a_u, b_u, b_l = relax
    if b_l is None:
        return b_u
    return torch.maximum((a_u - a_l) * lo + b_u - b_l, (a_u - a_l) * hi + b_u - b_l)
