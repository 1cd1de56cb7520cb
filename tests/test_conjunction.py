import numpy as np
import pytest
import torch

from crop_verify.bounds.conjunction import combined_maximum, refuted
from crop_verify.network import Network
from crop_verify.properties import Property
from crop_verify.verify import VerifyOptions, verify_property

D = torch.float64


def _grid_max_min(coef: torch.Tensor, offset: torch.Tensor, points: int = 81) -> torch.Tensor:
    """max over a grid of [0, 1]^2 of min_i (coef_i . x + offset_i): at most the true maximum."""
    g = torch.linspace(0, 1, points, dtype=D)
    grid = torch.stack(torch.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    return (torch.einsum("nrd,gd->ngr", coef, grid) + offset[:, None, :]).amin(-1).amax(-1)


@pytest.mark.parametrize("rows", [2, pytest.param(5, marks=pytest.mark.slow)])
def test_a_refuted_group_has_a_negative_row_at_every_grid_point_and_few_refutable_ones_are_missed(rows):
    gen = torch.Generator().manual_seed(rows)
    n = 400
    coef = torch.randn(n, rows, 2, generator=gen, dtype=D)
    offset = torch.randn(n, rows, generator=gen, dtype=D) * 0.7 - 0.3
    lo, hi = torch.zeros(n, 2, dtype=D), torch.ones(n, 2, dtype=D)
    cut = refuted(coef, offset, lo, hi)
    best = _grid_max_min(coef, offset)
    assert not bool((cut & (best >= 0)).any())  # soundness: never refuted where all rows hold at a point
    single = ((coef.clamp(min=0).sum(-1) + offset) < 0).any(-1)
    assert bool((cut & ~single).any())  # and it refutes groups that no single row refutes
    refutable = best < -1e-3
    assert int((refutable & ~cut).sum()) <= 0.05 * int(refutable.sum())


def test_two_rows_that_cover_the_box_only_together():
    # r1 = 0.45 - x < 0 for x > 0.45, r2 = x - 0.55 < 0 for x < 0.55: no point has both >= 0
    coef = torch.tensor([[[-1.0], [1.0]]], dtype=D)
    lo, hi = torch.zeros(1, 1, dtype=D), torch.ones(1, 1, dtype=D)
    assert bool(refuted(coef, torch.tensor([[0.45, -0.55]], dtype=D), lo, hi)[0])
    # r1 = 0.55 - x, r2 = x - 0.45: both >= 0 on [0.45, 0.55]
    assert not bool(refuted(coef, torch.tensor([[0.55, -0.45]], dtype=D), lo, hi)[0])
    # touching at x = 0.5 (a tie is unsafe): not refuted
    assert not bool(refuted(coef, torch.tensor([[0.5, -0.5]], dtype=D), lo, hi)[0])


def test_the_combined_maximum_bounds_every_corner():
    gen = torch.Generator().manual_seed(3)
    coef, offset = torch.randn(200, 3, 4, generator=gen, dtype=D) * 1e3, torch.randn(200, 3, generator=gen, dtype=D)
    lam = torch.rand(200, 3, generator=gen, dtype=D)
    lo = torch.rand(200, 4, generator=gen, dtype=D) * 0.5
    hi = lo + 0.5
    value, _ = combined_maximum(coef, offset, lam, lo, hi)
    corners = torch.tensor(np.array(np.meshgrid(*[[0, 1]] * 4)).reshape(4, -1).T, dtype=D)
    x = lo[:, None] + corners[None] * (hi - lo)[:, None]
    at = torch.einsum("nr,ncr->nc", lam, torch.einsum("nrd,ncd->ncr", coef, x) + offset[:, None])
    assert bool((value >= at.amax(-1)).all())


def test_the_box_search_proves_at_the_root_what_two_actions_cover_together():
    """Actions (0.45, x, 1 - x) on x in [0, 1], action 0 forbidden: never chosen, as max(x, 1 - x) >= 0.5. Each
    of the two rows alone fails somewhere in the box; their average is -0.05 everywhere."""
    net = Network((np.array([[1.0], [-1.0]]), np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])),
                  (np.array([0.0, 1.0]), np.array([0.45, 0.0, 0.0])))
    res = verify_property(net, Property("covered", (0.0,), (1.0,), (0,)), VerifyOptions(time_limit=10))
    assert res.upper_pct == 0.0 and res.status == "exact" and res.boxes == 1
