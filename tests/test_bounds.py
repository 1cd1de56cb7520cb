"""Bound rules: IBP and CROWN enclose the network, the ReLU relaxation is valid, half-space volumes are rigorous."""

import math
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import example, given, settings
from hypothesis import strategies as st

from crop_verify.bounds import BoundNet, crown, halfspace_share, ibp, linear, relaxation
from crop_verify.network import Network, random_network


def _boxes(d: int, batch: int, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    a = torch.rand(batch, d, generator=gen, dtype=torch.float64)
    b = torch.rand(batch, d, generator=gen, dtype=torch.float64) ** 3
    lo = a * (1 - b)
    return lo, lo + b * torch.rand(batch, 1, generator=gen, dtype=torch.float64)


def _samples(lo: torch.Tensor, hi: torch.Tensor, count: int, gen: torch.Generator) -> torch.Tensor:
    t = torch.rand(lo.shape[0], count, lo.shape[1], generator=gen, dtype=torch.float64)
    t[:, :2] = torch.tensor([0.0, 1.0], dtype=torch.float64).view(1, 2, 1)  # two corners
    return lo[:, None] + (hi - lo)[:, None] * t


@pytest.mark.slow
@settings(max_examples=25, deadline=None)
@given(st.lists(st.integers(1, 12), min_size=1, max_size=4), st.integers(1, 5), st.integers(2, 5),
       st.integers(0, 10_000), st.floats(0.1, 3.0))
def test_ibp_and_crown_enclose_sampled_outputs(hidden, inputs, outputs, seed, scale):
    check_enclosure(hidden, inputs, outputs, seed, scale)


@pytest.mark.parametrize("hidden,inputs,outputs,seed,scale", [([8, 8], 3, 4, 0, 1.0), ([12], 5, 2, 1, 3.0),
                                                               ([4, 6, 5], 2, 3, 2, 0.3)])
def test_ibp_and_crown_enclose_sampled_outputs_in_the_fast_loop(hidden, inputs, outputs, seed, scale):
    check_enclosure(hidden, inputs, outputs, seed, scale)


def check_enclosure(hidden: list[int], inputs: int, outputs: int, seed: int, scale: float) -> None:
    """IBP and CROWN bounds, CROWN's linear functions and every layer's pre-activation bounds contain the outputs
    and pre-activations of sampled points (two corners among them) of random boxes."""
    net = random_network([inputs, *hidden, outputs], seed=seed, scale=scale)
    rng = np.random.default_rng(seed)
    spec = rng.normal(size=(3, outputs))
    lower = rng.uniform(-2, 0, inputs)
    bnet = BoundNet.from_network(net, lower, lower + rng.uniform(0, 2, inputs), spec)
    gen = torch.Generator().manual_seed(seed)
    lo, hi = _boxes(bnet.input_size, 16, gen)
    u = _samples(lo, hi, 300, gen)
    f = bnet.forward(u.reshape(-1, bnet.input_size)).reshape(16, 300, -1)
    tol = 1e-12 * (1 + float(f.abs().max()))  # the float forward pass itself is off by rounding; bounds are not
    ib, cr = ibp(bnet, lo, hi), crown(bnet, lo, hi)
    for bound in (ib, cr):
        assert torch.all(f >= bound.lower[:, None] - tol) and torch.all(f <= bound.upper[:, None] + tol)
    assert torch.all(cr.upper - cr.lower <= ib.upper - ib.lower + tol)
    lin_lo = torch.einsum("bmd,bsd->bsm", cr.lower_A, u) + cr.lower_c[:, None]
    lin_hi = torch.einsum("bmd,bsd->bsm", cr.upper_A, u) + cr.upper_c[:, None]
    assert torch.all(f >= lin_lo - tol) and torch.all(f <= lin_hi + tol)
    h = u.reshape(-1, bnet.input_size)
    for k in range(len(hidden)):
        h = h @ bnet.weights[k].T + bnet.biases[k]
        z = h.reshape(16, 300, -1)
        for bound in (ib, cr):
            assert torch.all(z >= bound.pre_lower[k][:, None] - tol)
            assert torch.all(z <= bound.pre_upper[k][:, None] + tol)
        h = h.clamp(min=0)


@pytest.mark.parametrize("semantics", ["float64", "float32"])
def test_crown_of_a_batch_is_crown_of_each_box_alone(semantics, monkeypatch):
    """Each box's bounds come from its own relaxations only: the intermediate rows of all boxes are bounded as one
    flat batch of (box, neuron) rows, so a row reading another box's slopes would show here, on boxes whose unstable
    counts differ (and with parent bounds given as ``known``, as the search passes them). The first hidden layer's
    all-rows product, which a batch chooses by its largest count, is kept out."""
    monkeypatch.setattr(linear, "TWO_PRODUCT_SHARE", 2.0)
    net = random_network([4, 10, 9, 8, 3], seed=3, scale=1.0)
    spec = np.random.default_rng(3).normal(size=(2, 3))
    bnet = BoundNet.from_network(net, -np.ones(4), np.ones(4), spec, semantics=semantics)
    lo, hi = _boxes(bnet.input_size, 24, torch.Generator().manual_seed(3))
    parent = crown(bnet, lo * 0.9, hi + (1 - hi) * 0.1)
    known = tuple((a, b) for a, b in zip(parent.pre_lower, parent.pre_upper))
    unstable = [int(((a < 0) & (b > 0)).sum(-1).max()) for a, b in known]
    assert max(unstable) >= 2 and min(int(((a < 0) & (b > 0)).sum(-1).min()) for a, b in known) < max(unstable)
    for parents in (None, known):
        batch = crown(bnet, lo, hi, parents)
        for i in range(lo.shape[0]):
            own = None if parents is None else tuple((a[i:i + 1], b[i:i + 1]) for a, b in parents)
            alone = crown(bnet, lo[i:i + 1], hi[i:i + 1], own)
            for x, y in [(batch.lower[i], alone.lower[0]), (batch.upper[i], alone.upper[0]),
                         *((a[i], b[0]) for a, b in zip(batch.pre_lower, alone.pre_lower)),
                         *((a[i], b[0]) for a, b in zip(batch.pre_upper, alone.pre_upper))]:
                assert torch.allclose(x, y, rtol=1e-12, atol=1e-12), (i, x, y)


@pytest.mark.slow
def test_crown_is_much_tighter_than_ibp_on_a_wide_network():
    net = random_network([23, 64, 64, 6], seed=3)
    bnet = BoundNet.from_network(net, np.zeros(23), np.ones(23), np.eye(6)[:5] - np.eye(6)[1:])
    gen = torch.Generator().manual_seed(0)
    lo = torch.rand(256, 23, generator=gen, dtype=torch.float64) * 0.9
    ib, cr = ibp(bnet, lo, lo + 0.1), crown(bnet, lo, lo + 0.1)
    assert (ib.upper - ib.lower).mean() > 3 * (cr.upper - cr.lower).mean()


@pytest.mark.slow
@given(st.floats(-5, 5), st.floats(0, 5), st.integers(0, 1000))
def test_relaxation_is_valid(lo, width, seed):
    lo_t, hi_t = torch.tensor([lo], dtype=torch.float64), torch.tensor([lo + width], dtype=torch.float64)
    alpha, s, t, _ = relaxation(lo_t, hi_t)
    z = torch.linspace(lo, lo + width, 101, dtype=torch.float64)
    relu = z.clamp(min=0)
    assert 0 <= alpha.item() <= 1
    assert torch.all(alpha * z <= relu + 1e-12) and torch.all(relu <= s * z + t + 1e-12 * (1 + abs(lo)))


def test_bound_net_folds_the_box_fixed_and_ignored_inputs():
    w1 = np.array([[1.0, 2.0, 0.0, -1.0], [0.5, 0.0, 0.0, 1.0]])
    net = Network((w1, np.array([[1.0, -1.0]])), (np.zeros(2), np.zeros(1)))
    lower, upper = np.array([0.0, 0.3, -1.0, -1.0]), np.array([1.0, 0.3, 1.0, 2.0])
    bnet = BoundNet.from_network(net, lower, upper)
    assert bnet.free.tolist() == [0, 3]  # 1 is fixed, 2 is ignored by the network
    u = np.random.default_rng(0).random((50, 2))
    x = bnet.to_input(u)
    assert np.all(x[:, 1] == 0.3) and np.allclose(x[:, [0, 3]], lower[[0, 3]] + u * (upper - lower)[[0, 3]])
    assert np.allclose(bnet.forward(torch.from_numpy(u)).numpy(), net.forward(x), atol=1e-12)
    assert 0 < float(bnet.interval_error[-1].max()) < 1e-13


def _mc_share(coef: torch.Tensor, offset: torch.Tensor, count: int, seed: int) -> torch.Tensor:
    t = torch.rand(count, coef.shape[1], generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    return ((t @ coef.T + offset) >= 0).to(torch.float64).mean(0)


@pytest.mark.slow
@settings(max_examples=30, deadline=None)
@given(st.integers(1, 10), st.integers(0, 10_000), st.floats(0.0, 4.0))
@example(8, 352, 4.0)  # found by a CI run: sound, but wider than the tightness check allowed
def test_halfspace_share_encloses_monte_carlo(d, seed, spread):
    gen = torch.Generator().manual_seed(seed)
    coef = torch.randn(40, d, generator=gen, dtype=torch.float64) * 10 ** (
        -spread * torch.rand(40, d, generator=gen, dtype=torch.float64))
    coef[0, 0] = 0.0
    offset = (torch.rand(40, generator=gen, dtype=torch.float64) - 0.5) * coef.abs().sum(-1) * 1.5
    lo, hi = halfspace_share(coef, offset)
    assert torch.all((lo >= 0) & (lo <= hi) & (hi <= 1))
    n = 40_000
    mc = _mc_share(coef, offset, n, seed)
    margin = 5 * math.sqrt(0.25 / n)
    assert torch.all(mc >= lo - margin) and torch.all(mc <= hi + margin)
    if d <= 8 and spread <= 2:  # every coefficient handled exactly: only rounding remains, unless the coefficients
        assert torch.median(hi - lo) < 1e-6  # span many decades (d=8, seed=352, spread=4: a median width of 2.2e-6)


def test_halfspace_share_closed_forms():
    coef = torch.tensor([[1.0, 1.0, 1.0], [1.0, 1.0, 1.0], [2.0, 0.0, 0.0], [1.0, -1.0, 0.0], [0.0, 0.0, 0.0],
                         [0.0, 0.0, 0.0], [1.0, 1.0, 1.0]], dtype=torch.float64)
    offset = torch.tensor([-2.5, -1.5, -0.5, 0.0, 0.0, -1e-300, 0.5], dtype=torch.float64)
    truth = torch.tensor([1 / 48, 0.5, 0.75, 0.5, 1.0, 0.0, 1.0], dtype=torch.float64)
    lo, hi = halfspace_share(coef, offset)
    assert torch.all(lo <= truth) and torch.all(truth <= hi) and torch.all(hi - lo < 1e-12)
    assert lo[4] == 1.0 and hi[5] == 0.0 and lo[6] == 1.0


@pytest.mark.slow
def test_halfspace_share_many_dimensions_moves_the_rest_into_the_offset():
    gen = torch.Generator().manual_seed(1)
    coef = torch.randn(200, 23, generator=gen, dtype=torch.float64)
    coef[:, :3] *= 20  # a few dominant inputs, as in trained policies
    offset = torch.randn(200, generator=gen, dtype=torch.float64) * 5
    lo, hi = halfspace_share(coef, offset)
    mc = _mc_share(coef, offset, 100_000, 2)
    margin = 5 * math.sqrt(0.25 / 100_000)
    assert torch.all(mc >= lo - margin) and torch.all(mc <= hi + margin)
    assert (hi - lo).mean() < 0.2


@pytest.mark.parametrize("d", [1, 3, 8, 23])
def test_one_sided_halfspace_share_is_that_side_of_the_two_sided_one(d):
    """``side="lower"`` ("upper") gives the very bound that both sides give, and only the cheap range bound on the
    other side; the counting search asks for one side of each row."""
    gen = torch.Generator().manual_seed(d)
    coef = torch.randn(300, d, generator=gen, dtype=torch.float64) * 3 ** torch.randn(300, d, generator=gen,
                                                                                       dtype=torch.float64)
    offset = (torch.rand(300, generator=gen, dtype=torch.float64) - 0.5) * coef.abs().sum(-1)
    lo, hi = halfspace_share(coef, offset)
    only_lo, loose_hi = halfspace_share(coef, offset, side="lower")
    loose_lo, only_hi = halfspace_share(coef, offset, side="upper")
    assert torch.equal(only_lo, lo) and torch.equal(only_hi, hi)
    assert torch.all(loose_hi >= hi) and torch.all(loose_lo <= lo) and torch.all(loose_hi >= only_lo)
    assert bool((hi - lo < 0.5).any())  # the two-sided bound is not the trivial one
    with pytest.raises(ValueError, match="side"):
        halfspace_share(coef, offset, side="left")


@pytest.mark.parametrize("scale", [1e-8, 1.0, 1e8])
def test_halfspace_share_is_scale_invariant(scale):
    coef = torch.tensor([[0.3, 0.5, 0.9, 0.2]], dtype=torch.float64)
    lo, hi = halfspace_share(coef * scale, torch.tensor([-0.7], dtype=torch.float64) * scale)
    ref_lo, ref_hi = halfspace_share(coef, torch.tensor([-0.7], dtype=torch.float64))
    assert torch.allclose(lo, ref_lo, atol=1e-12) and torch.allclose(hi, ref_hi, atol=1e-12)
    assert hi - lo < 1e-12


def _dyadic_network(sizes: list[int], scale: float, bits: int, seed: int) -> Network:
    """A random network whose weights are multiples of 2^-bits, so exact integer arithmetic can evaluate it."""
    rng = np.random.default_rng(seed)
    layers = [(np.round(rng.normal(0, scale, (m, n)) * 2 ** bits) / 2 ** bits,
               np.round(rng.normal(0, scale, m) * 2 ** bits) / 2 ** bits) for n, m in zip(sizes, sizes[1:])]
    return Network.from_layers(layers)


def _exact_rows(net: Network, x: np.ndarray, spec: np.ndarray, offset: np.ndarray) -> list[Fraction]:
    """``spec @ net(x) + offset`` in exact rational arithmetic (Python integers scaled by powers of two)."""
    h = [Fraction(float(v)) for v in x]
    for k, (w, b) in enumerate(zip(net.weights, net.biases)):
        den = max(v.denominator for v in h)
        ints = np.array([int(v * den) for v in h], dtype=object)
        wi = np.array([[Fraction(float(v)) for v in row] for row in w], dtype=object)
        h = [Fraction(z) / den + Fraction(float(c)) for z, c in zip(wi @ ints, b)]
        if k < len(net.weights) - 1:
            h = [max(v, Fraction(0)) for v in h]
    return [sum((Fraction(float(s)) * v for s, v in zip(row, h)), Fraction(float(o))) for row, o in zip(spec, offset)]


@pytest.mark.slow
def test_bounds_contain_exact_rational_values_on_a_deep_wide_network_with_large_weights():
    """Soundness in floating point: 10 hidden layers of 256, weights around 1e3 (outputs around 1e40), boxes that
    are points or one float wide. Every bound, IBP and CROWN, scalar and linear, contains the exact value."""
    net = _dyadic_network([6, *[256] * 10, 5], scale=1e3, bits=8, seed=7)
    rng = np.random.default_rng(1)
    spec = np.array([[1.0, -1.0, 0, 0, 0], [0, 0, 1.0, 0, -1.0], [0.5, 0.25, 0, -1.0, 0]])
    offset = np.array([0.0, 1e30, -3.0])
    for trial in range(4):
        x = np.round(rng.uniform(-1, 1, 6) * 2 ** 20) / 2 ** 20
        upper = x.copy()
        if trial:  # a box one float wide in a few dimensions; the first trial is a single point
            upper[:trial] = np.nextafter(x[:trial], np.inf)
        bnet = BoundNet.from_network(net, x, upper, spec, offset)
        exact = _exact_rows(net, x, spec, offset)
        zero = torch.zeros(1, bnet.input_size, dtype=torch.float64)
        for b in (ibp(bnet, zero, zero + 1), crown(bnet, zero, zero + 1)):
            for r, value in enumerate(exact):
                assert Fraction(float(b.lower[0, r])) <= value <= Fraction(float(b.upper[0, r]))
        cr = crown(bnet, zero, zero + 1)
        for r, value in enumerate(exact):  # the linear bounds at u = 0, i.e. at x itself
            assert Fraction(float(cr.lower_c[0, r])) <= value <= Fraction(float(cr.upper_c[0, r]))


def test_every_registered_bound_rule_is_implemented_and_declares_what_it_returns():
    from crop_verify.bounds import RULES, LinearBounds
    from crop_verify.registry import BOUNDS

    assert tuple(RULES) == BOUNDS
    net = random_network([3, 4, 2], seed=0)
    bnet = BoundNet.from_network(net, np.zeros(3), np.ones(3))
    lo = torch.zeros(2, 3, dtype=torch.float64)
    for rule in RULES.values():
        b = rule.bound(bnet, lo, lo + 0.5, None)
        assert isinstance(b, LinearBounds) == rule.linear and rule.chunk > 0


@pytest.mark.slow
@settings(max_examples=60, deadline=None)
@given(st.sampled_from(["tanh", "sigmoid"]), st.floats(-8, 8), st.floats(0, 8))
def test_smooth_relaxations_are_valid(kind, lo, width):
    lo_t, hi_t = torch.tensor([lo], dtype=torch.float64), torch.tensor([lo + width], dtype=torch.float64)
    a_l, a_u, b_u, b_l = relaxation(lo_t, hi_t, kind)
    z = torch.linspace(lo, lo + width, 2001, dtype=torch.float64)
    f = torch.tanh(z) if kind == "tanh" else torch.sigmoid(z)
    assert torch.all(a_l * z + b_l <= f) and torch.all(f <= a_u * z + b_u)


@pytest.mark.slow
@settings(max_examples=20, deadline=None)
@given(st.lists(st.sampled_from(["relu", "tanh", "sigmoid"]), min_size=1, max_size=3), st.integers(0, 10_000))
def test_bounds_enclose_networks_with_smooth_activations(activations, seed):
    net = random_network([3, *[8] * len(activations), 4], seed=seed, scale=2.0, activations=tuple(activations))
    rng = np.random.default_rng(seed)
    bnet = BoundNet.from_network(net, -np.ones(3), np.ones(3), rng.normal(size=(2, 4)))
    gen = torch.Generator().manual_seed(seed)
    lo, hi = _boxes(3, 16, gen)
    u = _samples(lo, hi, 300, gen)
    f = bnet.forward(u.reshape(-1, 3)).reshape(16, 300, -1)
    tol = 1e-12 * (1 + float(f.abs().max()))
    ib, cr = ibp(bnet, lo, hi), crown(bnet, lo, hi)
    for bound in (ib, cr):
        assert torch.all(f >= bound.lower[:, None] - tol) and torch.all(f <= bound.upper[:, None] + tol)
    lin_lo = torch.einsum("bmd,bsd->bsm", cr.lower_A, u) + cr.lower_c[:, None]
    lin_hi = torch.einsum("bmd,bsd->bsm", cr.upper_A, u) + cr.upper_c[:, None]
    assert torch.all(f >= lin_lo - tol) and torch.all(f <= lin_hi + tol)
    assert (cr.upper - cr.lower).mean() <= (ib.upper - ib.lower).mean() + tol


@pytest.mark.slow
def test_decide_boxes_agrees_with_sampling_on_many_boxes_of_mixed_sizes():
    """decide_boxes on 61 boxes of a 23-64-64-6 network (the shape of a CROP rollout; it once failed on a
    non-contiguous view): a box called safe or violated has every sampled point so."""
    from crop_verify.bounds import decide_boxes
    from crop_verify.estimate import violates

    net = random_network([23, 64, 64, 6], seed=0)
    rng = np.random.default_rng(0)
    centre, half = rng.random((61, 23)), rng.random((61, 23)) ** 3 * 0.5
    forbidden = np.zeros((61, 6), bool)
    forbidden[:, 0] = True
    forbidden[::3, 2] = True
    safe, violated = decide_boxes(net, centre - half, centre + half, forbidden)
    assert safe.sum() > 0 and not np.any(safe & violated)
    x = centre[:, None] - half[:, None] + 2 * half[:, None] * rng.random((61, 500, 23))
    y = torch.from_numpy(net.forward(x.reshape(-1, 23))).reshape(61, 500, 6)
    bad = violates(y, torch.from_numpy(forbidden)[:, None, :].expand(-1, 500, -1)).numpy()
    assert not bad[safe].any() and bad[violated].all()



def test_decide_boxes_bounds_each_pair_once_and_decides_as_all_ordered_pairs_would():
    """The lower bound of ``y_k - y_j`` that decide_boxes takes as minus CROWN's upper bound of ``y_j - y_k`` is
    the lower bound CROWN gives for ``y_k - y_j`` itself: on 40 boxes and random forbidden sets, the decisions equal
    those read from all A^2 ordered differences bounded directly, and some boxes are decided each way."""
    from crop_verify.bounds import decide_boxes

    net = random_network([23, 64, 64, 6], seed=3)
    rng = np.random.default_rng(3)
    centre, half = rng.random((40, 23)), rng.random((40, 23)) ** 4 * 0.3
    forbidden = rng.random((40, 6)) < 0.3
    lower, upper = centre - half, centre + half
    safe, violated = decide_boxes(net, lower, upper, forbidden)
    eye = np.eye(6)
    bnet = BoundNet.from_network(net, lower.min(0), upper.max(0), (eye[:, None] - eye[None]).reshape(-1, 6))
    free, width = bnet.free, bnet.width[bnet.free]
    u_lo = np.clip(np.nextafter((lower[:, free] - bnet.x0[free]) / width, -np.inf), 0, 1)
    u_hi = np.clip(np.nextafter((upper[:, free] - bnet.x0[free]) / width, np.inf), 0, 1)
    low = crown(bnet, torch.from_numpy(u_lo), torch.from_numpy(u_hi)).lower.numpy().reshape(40, 6, 6)
    allowed = ~forbidden
    want_safe = (((low > 0) | ~forbidden[:, None, :]).all(2) & allowed).any(1)
    want_violated = (((low >= 0) | ~allowed[:, None, :]).all(2) & forbidden).any(1)
    assert np.array_equal(safe, want_safe) and np.array_equal(violated, want_violated)
    assert safe.any() and violated.any() and not (safe | violated).all()

ACAS = Path(__file__).resolve().parents[2] / "shared" / "benchmarks" / "acasxu"


@pytest.mark.skipif(not ACAS.is_dir(), reason="needs ../shared/benchmarks/acasxu")
@pytest.mark.slow
def test_margins_on_acasxu_are_below_1e9_of_the_output_scale(monkeypatch):
    """The rounding margins on ACAS Xu N2_1 over property 3's box, measured as the change they make to the bounds
    (intermediate layers' margins carried through included): CROWN's at most 1e-9 of the output scale (the largest
    output magnitude on the box), IBP's at most 1e-7 of it (IBP's own widths there are about 1). The old global
    margin was 0.18."""
    import crop_verify.bounds.net as bound_net
    from crop_verify.onnx_io import load_onnx
    from crop_verify.vnnlib import read_vnnlib

    net = load_onnx(ACAS / "ACASXU_run2a_2_1_batch_2000.onnx")
    prop = read_vnnlib(ACAS / "prop_3.vnnlib").properties[0]
    spec, offset, _ = prop.region(5).matrices()
    gen = torch.Generator().manual_seed(0)
    lo = torch.rand(64, 5, generator=gen, dtype=torch.float64) * 0.9
    hi = lo + 0.1

    def bound_all():
        bnet = BoundNet.from_network(net, np.array(prop.lower), np.array(prop.upper), spec, offset)
        return bnet, ibp(bnet, lo, hi), crown(bnet, lo, hi)

    _, ib, cr = bound_all()
    box_lo, box_hi = np.array(prop.lower), np.array(prop.upper)
    x = box_lo + (box_hi - box_lo) * np.random.default_rng(0).random((20_000, 5))
    scale = float(np.abs(net.forward(x)).max())
    monkeypatch.setattr(bound_net, "gamma", lambda n: 0.0)
    monkeypatch.setattr(bound_net, "UNIT", 0.0)
    _, ib0, cr0 = bound_all()
    for with_margin, without, share in ((ib, ib0, 1e-7), (cr, cr0, 1e-9)):
        change = max(float((without.lower - with_margin.lower).max()), float((with_margin.upper - without.upper).max()))
        assert 0 <= change <= share * scale
    assert float((cr0.lower - cr.lower).max()) > 0  # the margins are there
