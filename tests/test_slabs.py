import math

import numpy as np
import pytest
import torch

from crop_verify.bounds import BoundNet, crown
from crop_verify.bounds.slabs import cut_boxes, safe_levels
from crop_verify.network import Network
from crop_verify.verify import MIN_WIDTH

D = torch.float64


def _one_row(t: float) -> int:
    """Halvings cut from [0, 1] for the single row u(x) = x - t."""
    coef, offset = torch.tensor([[[1.0]]], dtype=D), torch.tensor([[-t]], dtype=D)
    lo, hi = torch.zeros(1, 1, dtype=D), torch.ones(1, 1, dtype=D)
    levels, cut_low = safe_levels(coef, offset, lo, hi, 1, 1, torch.ones(1, 1, dtype=torch.bool), MIN_WIDTH)
    assert bool(cut_low[0, 0]) or int(levels[0, 0]) == 0
    return int(levels[0, 0])


def test_a_cut_never_removes_a_point_where_the_row_can_be_reached():
    """u = x - t >= 0 only for x >= t: the removed [0, 1 - 2^-k) lies below t, for every t, also right at the
    powers of two (where the rounding margin gives a level up rather than risk a tie)."""
    rng = np.random.default_rng(0)
    ts = [*rng.uniform(0, 1, 500), 0.5, 0.75, 0.5 + 1e-9, 0.75 + 1e-12, 1 - 2.0 ** -20, 1.0, 0.0]
    for t in ts:
        k = _one_row(float(t))
        assert 1 - 2.0 ** -k <= t or k == 0
    assert _one_row(0.5 + 1e-6) == 1 and _one_row(0.75 + 1e-6) == 2 and _one_row(0.3) == 0


def _net(seed: int, sizes=(3, 12, 12, 4)) -> Network:
    rng = np.random.default_rng(seed)
    return Network([rng.normal(size=(o, i)) / np.sqrt(i) for i, o in zip(sizes[:-1], sizes[1:])],
                   [rng.normal(size=o) * 0.3 for o in sizes[1:]])


@pytest.mark.parametrize("seed", [0, *(pytest.param(s, marks=pytest.mark.slow) for s in (1, 2, 3))])
def test_the_removed_part_of_each_box_holds_no_unsafe_point_of_the_network(seed):
    """Two groups of two rows (unsafe where both rows of a group are >= 0): on 300 random boxes, 200,000 sampled
    points of the removed parts reach no open group, the kept boxes are dyadic parts of their boxes, and some boxes
    are cut (or the test would prove nothing)."""
    net = _net(seed)
    rng = np.random.default_rng(seed + 10)
    matrix = rng.normal(size=(4, 4))
    y = net.forward(rng.uniform(-1, 1, (20_000, 3))) @ matrix.T
    offset = -np.quantile(y, 0.8, axis=0)  # each row >= 0 on a fifth of the cube
    bnet = BoundNet.from_network(net, -np.ones(3), np.ones(3), matrix, offset)
    gen = torch.Generator().manual_seed(seed)
    depth = torch.randint(1, 4, (300, 3), generator=gen)
    side = torch.ldexp(torch.ones(300, 3, dtype=D), -depth)
    lo = torch.floor(torch.rand(300, 3, generator=gen, dtype=D) / side) * side
    hi = lo + side
    with torch.inference_mode():
        b = crown(bnet, lo, hi)
        open_groups = ~(b.upper.view(300, 2, 2) < 0).any(-1)
        kept_lo, kept_hi, total = cut_boxes(b.upper_A, b.upper_c, lo, hi, 2, 2, open_groups, MIN_WIDTH)
    cut = total > 0
    assert int(cut.sum()) >= 20
    assert bool(((kept_lo >= lo) & (kept_hi <= hi)).all())
    volume = ((kept_hi - kept_lo) / side).prod(-1)
    assert torch.equal(volume, torch.ldexp(torch.ones_like(volume), -total))
    idx = torch.nonzero(cut).flatten()
    pick = idx[torch.randint(len(idx), (400_000,), generator=gen)]
    u = lo[pick] + torch.rand(len(pick), 3, generator=gen, dtype=D) * side[pick]
    outside = ((u < kept_lo[pick]) | (u > kept_hi[pick])).any(-1)
    u, pick = u[outside], pick[outside]
    assert len(u) >= 100_000
    out = net.forward(bnet.to_input(u.numpy())) @ matrix.T + offset
    reached = (out.reshape(-1, 2, 2) >= 0).all(-1) & open_groups[pick].numpy()
    assert not reached.any()


def test_a_safe_box_or_one_without_open_groups_is_not_cut():
    coef = torch.tensor([[[1.0, 0.0]], [[1.0, 0.0]]], dtype=D)
    offset = torch.tensor([[-0.9], [-0.9]], dtype=D)
    lo, hi = torch.zeros(2, 2, dtype=D), torch.ones(2, 2, dtype=D)
    open_groups = torch.tensor([[True], [False]])
    _, _, total = cut_boxes(coef, offset, lo, hi, 1, 1, open_groups, MIN_WIDTH)
    assert total.tolist() == [3, 0]  # x >= 0.9 keeps the top eighth of side 0; the other box has nothing open
    narrow = torch.tensor([[0.0, 0.0]], dtype=D), torch.tensor([[math.ldexp(1.0, -51), 1.0]], dtype=D)
    _, _, total = cut_boxes(coef[:1], offset[:1] * 0 - math.ldexp(0.9, -51), *narrow, 1, 1, open_groups[:1],
                            MIN_WIDTH)
    assert total.tolist() == [1]  # a side of 2^-51 halves once, not below the exact-midpoint width
