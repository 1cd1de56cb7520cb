import numpy as np
import pytest
import torch

from crop_verify.estimate import (
    Estimate,
    counterexamples,
    estimate_properties,
    violates,
    violation_counts,
    wilson_interval,
)
from crop_verify.network import Network, random_network
from crop_verify.properties import Property, PropertySet


def test_violates_argmax_ties_and_multiple_forbidden():
    y = torch.tensor([[3.0, 1.0, 2.0], [1.0, 1.0, 0.0], [0.0, 2.0, 1.0], [0.0, 1.0, 2.0]])
    assert violates(y, torch.tensor([True, False, False])).tolist() == [True, True, False, False]
    assert violates(y, torch.tensor([False, True, True])).tolist() == [False, True, True, True]


def test_violates_argmin_and_broadcast():
    y = torch.tensor([[3.0, 1.0, 2.0], [0.0, 2.0, 1.0]])
    forbidden = torch.tensor([[False, True, False], [True, False, False]])
    assert violates(y, forbidden, True).tolist() == [True, True]
    assert violates(y, forbidden, torch.tensor([False, True])).tolist() == [False, True]
    assert violates(y[:, None, :].expand(2, 4, 3), forbidden[:, None, :]).shape == (2, 4)


def _half_network() -> Network:
    """y0 = x0, y1 = 0.5: action 0 is decided exactly where x0 >= 0.5 (x1 is ignored)."""
    return Network((np.array([[1.0, 0.0]]), np.array([[1.0], [0.0]])), (np.zeros(1), np.array([0.0, 0.5])))


def test_violation_counts_match_brute_force():
    net = random_network([5, 16, 16, 4], seed=3)
    rng = np.random.default_rng(0)
    lower = rng.uniform(-1, 0, size=(7, 5))
    upper = lower + rng.uniform(0, 1, size=(7, 5))
    upper[:, 2] = lower[:, 2]
    forbidden = rng.random((7, 4)) < 0.4
    forbidden[:, 0] = True
    argmin = np.arange(7) % 2 == 1
    counts = violation_counts(net.to_torch(), torch.tensor(lower), torch.tensor(upper), torch.tensor(forbidden),
                              500, torch.Generator().manual_seed(5), torch.tensor(argmin))
    u = torch.rand(500, 5, generator=torch.Generator().manual_seed(5), dtype=torch.float64).numpy()
    x = lower[:, None, :] + (upper - lower)[:, None, :] * u
    assert np.all(x[:, :, 2] == lower[:, None, 2])
    y = net.forward(x)
    y = np.where(argmin[:, None, None], -y, y)
    worst = np.where(forbidden[:, None, :], y, -np.inf).max(-1)
    best = np.where(forbidden[:, None, :], -np.inf, y).max(-1)
    assert counts.dtype == torch.int64
    assert counts.tolist() == (worst >= best).sum(1).tolist()


def test_chunking_over_properties_keeps_counts():
    net = random_network([4, 8, 3], seed=1)
    lower, upper = -torch.ones(6, 4, dtype=torch.float64), torch.ones(6, 4, dtype=torch.float64)
    forbidden = torch.eye(3, dtype=torch.bool).repeat(2, 1)
    whole = violation_counts(net.to_torch(), lower, upper, forbidden, 300, torch.Generator().manual_seed(0))
    chunked = violation_counts(net.to_torch(), lower, upper, forbidden, 300, torch.Generator().manual_seed(0),
                               chunk_points=300)
    assert whole.tolist() == chunked.tolist()
    assert whole[:3].tolist() == whole[3:].tolist()
    split = violation_counts(net.to_torch(), lower, upper, forbidden, 300, torch.Generator().manual_seed(0),
                             chunk_points=64)
    assert split.sum().item() == 2 * 300
    assert whole.sum().item() == 2 * 300


def test_closed_form_half_box():
    props = PropertySet(2, 2, (Property("half", (0.0, 0.0), (1.0, 1.0), (0,)),
                               Property("quarter", (0.25, -1.0), (0.75, -1.0), (0,)),
                               Property("low", (0.0, 0.0), (1.0, 1.0), (0,), decision="argmin")))
    half, quarter, low = estimate_properties(_half_network(), props, samples=20_000, seed=1)
    assert abs(half.pct - 50.0) < 1.5 and half.ci95_pct[0] < 50.0 < half.ci95_pct[1]
    assert abs(quarter.pct - 50.0) < 1.5
    assert abs(low.pct - 50.0) < 1.5 and abs(low.pct + half.pct - 100.0) < 1e-9


def test_estimate_properties_seeded_and_module_dtype():
    net = random_network([3, 10, 4], seed=2)
    props = PropertySet(3, 4, tuple(Property(f"p{a}", (-1.0,) * 3, (1.0,) * 3, (a,)) for a in range(4)))
    first = estimate_properties(net, props, samples=2000, seed=7)
    assert first == estimate_properties(net, props, samples=2000, seed=7)
    assert sum(e.violations for e in first) == 2000
    assert all(isinstance(e, Estimate) and e.samples == 2000 for e in first)
    as_float = estimate_properties(net.to_torch(torch.float32), props, samples=2000, seed=7)
    assert sum(e.violations for e in as_float) == 2000
    assert estimate_properties(net, props.with_properties(()), samples=10) == []


def test_wrong_output_size_is_an_error():
    net = random_network([3, 5, 2], seed=0)
    with pytest.raises(ValueError, match="outputs of shape"):
        violation_counts(net.to_torch(), torch.zeros(1, 3, dtype=torch.float64), torch.ones(1, 3, dtype=torch.float64),
                         torch.tensor([[True, False, False]]), 10)


def test_wilson_interval_known_values():
    assert wilson_interval(0, 10) == (0.0, pytest.approx(0.27753, abs=1e-4))
    low, high = wilson_interval(5, 10)
    assert low == pytest.approx(0.23659, abs=1e-4) and high == pytest.approx(0.76341, abs=1e-4)
    assert wilson_interval(10, 10)[1] == 1.0
    with pytest.raises(ValueError):
        wilson_interval(3, 0)


def test_counterexamples_lie_in_box_and_violate():
    lower = torch.tensor([[0.0, 0.0]], dtype=torch.float64)
    upper = torch.tensor([[1.0, 1.0]], dtype=torch.float64)
    (found,) = counterexamples(_half_network().to_torch(), lower, upper, torch.tensor([[True, False]]), 1000,
                               torch.Generator().manual_seed(0), limit=25)
    assert found.shape == (25, 2)
    assert np.all(found[:, 0] >= 0.5) and np.all(found <= 1.0)
