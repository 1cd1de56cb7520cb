import numpy as np
import pytest
import torch

from crop_verify.estimate import (
    Estimate,
    Regions,
    counterexamples,
    estimate_properties,
    property_tensors,
    violates,
    violation_counts,
    wilson_interval,
)
from crop_verify.network import Network, random_network
from crop_verify.properties import LinearConstraint, OutputRegion, Property, PropertySet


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


def test_violates_equals_its_definition_with_one_or_several_forbidden_actions():
    """Ties are frequent with integer outputs; a mask of one forbidden action per row (CROP's, read directly) and
    mixed masks give the rule ``max over forbidden >= max over allowed`` at every point."""
    gen = torch.Generator().manual_seed(0)
    y = torch.randint(0, 3, (7, 50, 6), generator=gen).double()
    single = torch.zeros(7, 1, 6, dtype=torch.bool)
    single[torch.arange(7), 0, torch.randint(0, 6, (7,), generator=gen)] = True
    mixed = single | (torch.rand(7, 1, 6, generator=gen) < 0.3)
    for forbidden in (single, mixed):
        want = [[max(y[p, s, k] for k in range(6) if forbidden[p, 0, k])
                 >= max((y[p, s, j] for j in range(6) if not forbidden[p, 0, j]), default=-np.inf)
                 for s in range(50)] for p in range(7)]
        assert violates(y, forbidden).tolist() == want
        assert violates(-y, forbidden, True).tolist() == want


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


def _region(*clauses) -> OutputRegion:
    return OutputRegion(tuple(tuple(LinearConstraint(tuple(c), k) for c, k in clause) for clause in clauses))


def test_regions_hold_exactly_like_output_region():
    rng = np.random.default_rng(4)
    regions = [_region([((1, -1, 0), 0.0), ((0, 0, 1), -0.2)], [((-1, 0, 0), -0.5)]),
               _region([((0, 1, -1), 0.3)]),
               Property("f", (0.0,), (1.0,), (0, 2), "argmin").region(3),
               _region([((1, 0, 0), -100.0)], [])]
    y = np.concatenate([rng.normal(size=(4, 400, 3)), rng.integers(-1, 2, size=(4, 400, 3)).astype(float)], axis=1)
    stacked = Regions.stack(regions, torch.float64)
    assert stacked.spec.shape == (4, 3, 3)
    assert stacked.valid.tolist() == [[True, True], [True, False], [True, True], [True, True]]
    held = stacked.holds(torch.tensor(y))
    assert held.shape == (4, 800) and 0 < held[:3].double().mean() < 1
    for p, region in enumerate(regions):
        assert held[p].tolist() == region.holds(y[p]).tolist()
    assert held[3].all()  # its empty clause always holds
    assert stacked.rows(slice(1, 3)).holds(torch.tensor(y[1:3])).tolist() == held[1:3].tolist()


@pytest.mark.slow
def test_general_regions_known_shares():
    """y0 = x0 on [0, 1]: y0 >= 0.75 is 25 %, (y0 <= 0.2) or (y0 >= 0.9) 30 %, 0.5 <= y0 <= 0.75 via y1 25 %."""
    props = PropertySet(2, 2, (
        Property("top", (0.0, 0.0), (1.0, 1.0), unsafe=_region([((1, 0), -0.75)])),
        Property("ends", (0.0, 0.0), (1.0, 1.0), unsafe=_region([((-1, 0), 0.2)], [((1, 0), -0.9)])),
        Property("band", (0.0, 0.0), (1.0, 1.0), unsafe=_region([((1, -1), 0.0), ((-1, 0), 0.75)])),
        Property("half", (0.0, 0.0), (1.0, 1.0), (0,)),
        Property("never", (0.0, 0.0), (1.0, 1.0), unsafe=_region([((1, 0), -2.0)])),
    ))
    top, ends, band, half, never = estimate_properties(_half_network(), props, samples=20_000, seed=3)
    for estimate, share in ((top, 25.0), (ends, 30.0), (band, 25.0), (half, 50.0)):
        assert abs(estimate.pct - share) < 1.5 and estimate.ci95_pct[0] < share < estimate.ci95_pct[1]
    assert never.violations == 0
    alone = estimate_properties(_half_network(), props.with_properties(props.properties[3:4]), samples=20_000, seed=3)
    assert alone == [half]  # the same points decide forbidden actions through either path


def test_property_tensors_pick_the_mask_or_regions_and_counterexamples_violate():
    props = PropertySet(2, 2, (Property("f", (0.0, 0.0), (1.0, 1.0), (0,)),))
    assert property_tensors(props, torch.float64)[2].dtype == torch.bool
    general = props.with_properties([*props, Property("g", (0.0, 0.0), (1.0, 1.0),
                                                      unsafe=_region([((-1, 0), 0.25)]))])
    lower, upper, unsafe, argmin = property_tensors(general, torch.float32)
    assert isinstance(unsafe, Regions) and unsafe.spec.dtype == torch.float32 and len(unsafe) == 2
    found = counterexamples(_half_network().to_torch(), lower.double(), upper.double(),
                            Regions.stack(general.regions(), torch.float64), 1000, torch.Generator().manual_seed(0),
                            argmin, limit=20)
    assert [f.shape for f in found] == [(20, 2), (20, 2)]
    assert np.all(found[0][:, 0] >= 0.5) and np.all(found[1][:, 0] <= 0.25)
    with pytest.raises(ValueError, match="regions must hold P = 1 properties, got 2"):
        violation_counts(_half_network().to_torch(), lower[:1].double(), upper[:1].double(),
                         Regions.stack(general.regions(), torch.float64), 10)
