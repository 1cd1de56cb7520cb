"""Branching rules as pure functions: widest, influence and smart pick the dimension their definitions say."""

import numpy as np
import torch

from crop_verify.bounds import BoundNet, crown, ibp
from crop_verify.branching import split_dims
from crop_verify.network import Network


def _abs_net() -> Network:
    """y0 = |x0| (through two ReLUs) + 0.01 x1; input 2 is used with a tiny weight."""
    w1 = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 1e-3]])
    w2 = np.array([[1.0, 1.0, 0.01], [0.0, 0.0, 0.0]])
    return Network((w1, w2), (np.zeros(3), np.zeros(2)))


def _case(rule: str, bounds=crown, root=(2.0, 2.0, 100.0)):
    net = _abs_net()
    bnet = BoundNet.from_network(net, -np.array(root) / 2, np.array(root) / 2, np.array([[1.0, -1.0]]))
    lo, hi = torch.zeros(1, 3, dtype=torch.float64), torch.ones(1, 3, dtype=torch.float64)
    b = bounds(bnet, lo, hi)
    need = torch.ones(1, 1, dtype=torch.bool)
    splittable = torch.ones(1, 3, dtype=torch.bool)
    return split_dims(rule, bnet, b, need, hi - lo, splittable, torch.tensor(root, dtype=torch.float64))


def test_widest_takes_the_largest_side_in_input_units():
    assert _case("widest").tolist() == [2]


def test_smart_credits_the_symmetric_relaxation_that_influence_misses():
    # |x0| relaxed on [-1, 1] has coefficient 0 on x0 in both linear bounds: influence sees only x1 and x2
    assert _case("influence").tolist() != [0]
    assert _case("smart").tolist() == [0]


def test_interval_bounds_use_a_sensitivity_bound_and_unsplittable_sides_are_never_chosen():
    net = _abs_net()
    bnet = BoundNet.from_network(net, -np.ones(3), np.ones(3), np.array([[1.0, -1.0]]))
    lo, hi = torch.zeros(1, 3, dtype=torch.float64), torch.ones(1, 3, dtype=torch.float64)
    b = ibp(bnet, lo, hi)
    need = torch.ones(1, 1, dtype=torch.bool)
    root = torch.full((3,), 2.0, dtype=torch.float64)
    assert split_dims("influence", bnet, b, need, hi - lo, torch.ones(1, 3, dtype=torch.bool), root).tolist() == [0]
    blocked = torch.tensor([[False, True, True]])
    assert split_dims("smart", bnet, b, need, hi - lo, blocked, root).tolist() == [1]
