"""The branch-and-bound driver: closed-form answers, Monte Carlo soundness, stop rules, options, witnesses."""

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import crop_verify.verify as verify_module
from crop_verify.estimate import violates
from crop_verify.network import Network, random_network
from crop_verify.properties import Property
from crop_verify.verify import (
    VerificationResult,
    VerifyOptions,
    rounded_down_sum,
    verify_properties,
    verify_property,
)

N = 23  # the navigation observation; the closed-form networks read only a few of these inputs


def exact(**options) -> VerifyOptions:
    """The verifier's logic in exact arithmetic: the float64 semantics (the float32 one: tests/test_execution.py)."""
    return VerifyOptions(**{"semantics": "float64", **options})


def _layer(rows: list[dict[int, float]], inputs: int) -> np.ndarray:
    w = np.zeros((len(rows), inputs))
    for i, row in enumerate(rows):
        for j, v in row.items():
            w[i, j] = v
    return w


def _box(**ranges: tuple[float, float]) -> tuple[tuple[float, ...], tuple[float, ...]]:
    lower, upper = [0.0] * N, [1.0] * N
    for key, (lo, hi) in ranges.items():
        lower[int(key[1:])], upper[int(key[1:])] = lo, hi
    return tuple(lower), tuple(upper)


def _diamond(r: float) -> Network:
    """Outputs (r - |x3| - |x7|, 0): action 0 wins inside the diamond |x3| + |x7| <= r."""
    w1 = _layer([{3: 1.0}, {3: -1.0}, {7: 1.0}, {7: -1.0}], N)
    return Network((w1, np.array([[-1.0, -1.0, -1.0, -1.0], [0.0, 0.0, 0.0, 0.0]])),
                   (np.zeros(4), np.array([r, 0.0])))


def _halfspace(threshold: float) -> Network:
    """Outputs (x0 + x5 + x9 - threshold, 0) through ReLUs that are stable on [0, 1]."""
    w1 = _layer([{0: 1.0}, {5: 1.0}, {9: 1.0}], N)
    return Network((w1, np.array([[1.0, 1.0, 1.0], [0.0, 0.0, 0.0]])), (np.zeros(3), np.array([-threshold, 0.0])))


def _assert_converged(res: VerificationResult, truth_pct: float, used: list[int]) -> None:
    assert res.lower_pct <= truth_pct <= res.upper_pct
    assert res.upper_pct - res.lower_pct < 1e-4
    assert res.status == "exact" and res.stop == "decided"
    ignored = np.setdiff1d(np.arange(N), used)
    assert np.all(res.split_counts[ignored] == 0)


@pytest.mark.parametrize("branching", ["smart", "widest"])  # "influence" alone starves x7 here: see below
def test_diamond_converges_to_its_area_and_splits_only_the_inputs_used(branching):
    lower, upper = _box(x3=(-1.0, 1.0), x7=(-1.0, 1.0))
    prop = Property("diamond", lower, upper, (0,))
    res = verify_property(_diamond(0.6), prop, exact(branching=branching, time_limit=20))
    _assert_converged(res, 100 * 2 * 0.6 ** 2 / 4, [3, 7])
    assert res.split_counts[[3, 7]].sum() > 0


@pytest.mark.slow
def test_influence_alone_misses_symmetric_relaxations_that_smart_credits():
    """|x7| relaxed on [-1, 1] has coefficient 0 in both linear bounds, so width x |coefficient| never picks x7."""
    lower, upper = _box(x3=(-1.0, 1.0), x7=(-1.0, 1.0))
    prop = Property("diamond", lower, upper, (0,))
    influence = verify_property(_diamond(0.6), prop, exact(branching="influence", time_limit=0.5))
    smart = verify_property(_diamond(0.6), prop, exact(branching="smart", time_limit=20))
    # influence never splits x7, however long it runs; smart decides every box (not a race against the clock)
    assert smart.status == "exact" and influence.upper_pct - influence.lower_pct > 10
    assert influence.split_counts[7] == 0 < smart.split_counts[7]


@pytest.mark.parametrize(("threshold", "truth"), [(2.5, 100 / 48), (1.5, 50.0), (0.5, 100 - 100 / 48)])
def test_halfspace_is_exact_without_splitting(threshold, truth):
    res = verify_property(_halfspace(threshold), Property("h", *_box(), (0,)), exact(time_limit=20))
    _assert_converged(res, truth, [0, 5, 9])
    assert res.boxes == 1 and res.split_counts.sum() == 0


def _maximum() -> Network:
    """Outputs (max(x2, x4) - 0.7, 0) = (relu(x2 - x4) + x4 - 0.7, 0): violation 1 - 0.7^2 on [0, 1]^2."""
    w1 = _layer([{2: 1.0, 4: -1.0}, {4: 1.0}], N)
    return Network((w1, np.array([[1.0, 1.0], [0.0, 0.0]])), (np.zeros(2), np.array([-0.7, 0.0])))


def test_maximum_with_unstable_relus_converges_by_splitting():
    res = verify_property(_maximum(), Property("max", *_box(), (0,)), exact(time_limit=20, tolerance_pct=1e-5))
    # the boxes around the corner (0.7, 0.7) are never affine: the gap shrinks with their volume
    assert res.stop == "tolerance" and res.upper_pct - res.lower_pct <= 1e-5
    assert res.lower_pct <= 51.0 <= res.upper_pct
    assert np.all(res.split_counts[np.setdiff1d(np.arange(N), [2, 4])] == 0)


def test_argmin_with_a_fixed_input_and_two_forbidden_actions():
    """Outputs (x0, x1, 0.2 + x6) with x6 fixed at 0.3, argmin, forbid {0, 1}: violation iff min(x0, x1) <= 0.5."""
    w1 = _layer([{0: 1.0}, {1: 1.0}, {6: 1.0}], N)
    net = Network((w1, np.eye(3)), (np.zeros(3), np.array([0.0, 0.0, 0.2])))
    prop = Property("argmin", *_box(x6=(0.3, 0.3)), (0, 1), decision="argmin")
    res = verify_property(net, prop, exact(time_limit=20))
    _assert_converged(res, 75.0, [0, 1])
    other = Property("argmin_far", *_box(x6=(0.3, 0.3), x0=(0.0, 0.9)), (1, 0), decision="argmin")
    res = verify_property(net, other, exact(time_limit=20, tolerance_pct=0.01))
    truth = 100 * (1 - (0.4 / 0.9) * 0.5)
    assert res.lower_pct <= truth <= res.upper_pct and res.upper_pct - res.lower_pct <= 0.01


@pytest.mark.parametrize("bounds", ["crown", "ibp"])
def test_property_that_holds_everywhere_is_exactly_zero(bounds):
    # |x3| - |x7| - |x3 - x7| - 0.05 < 0 by the triangle inequality, which the root box's bounds cannot show
    w1 = _layer([{3: 1.0}, {3: -1.0}, {7: 1.0}, {7: -1.0}, {3: 1.0, 7: -1.0}, {3: -1.0, 7: 1.0}], N)
    w2 = np.array([[1.0, 1.0, -1.0, -1.0, -1.0, -1.0], [0.0] * 6])
    net = Network((w1, w2), (np.zeros(6), np.array([-0.05, 0.0])))
    lower, upper = _box(x3=(-1.0, 1.0), x7=(-1.0, 1.0))
    res = verify_property(net, Property("safe", lower, upper, (0,)),
                          exact(bounds=bounds, tolerance_pct=100.0, time_limit=20))
    assert res.upper_pct == 0.0 and res.lower_pct == 0.0
    assert res.status == "exact" and res.stop == "decided" and res.boxes > 1


@pytest.mark.parametrize("bounds", ["crown", "ibp"])
def test_property_violated_everywhere_is_exactly_100(bounds):
    net = _diamond(2.5)
    lower, upper = _box(x3=(-1.0, 1.0), x7=(-1.0, 1.0))
    res = verify_property(net, Property("bad", lower, upper, (0,)), exact(bounds=bounds, time_limit=20))
    assert res.lower_pct == 100.0 and res.upper_pct == 100.0 and res.status == "exact"


def test_trivial_properties():
    net = random_network([N, 8, 3], seed=0)
    everything = verify_property(net, Property("all", *_box(), (0, 1, 2)), exact())
    assert (everything.lower_pct, everything.upper_pct, everything.status) == (100.0, 100.0, "exact")
    tie = Network((net.weights[0], np.vstack([net.weights[1][:1], net.weights[1][:1]])),
                  (net.biases[0], np.array([0.5, 0.5])))
    ties = verify_property(tie, Property("tie", *_box(), (1,)), exact())  # outputs always equal: ties violate
    assert (ties.lower_pct, ties.upper_pct) == (100.0, 100.0)
    x = np.random.default_rng(0).random(N)
    point = verify_property(net, Property("point", tuple(x), tuple(x), (1,)), exact())
    y = net.forward(x)
    expected = 100.0 if y[1] >= max(y[0], y[2]) else 0.0
    assert point.lower_pct == point.upper_pct == expected and point.status == "exact"


def _monte_carlo_pct(net: Network, prop: Property, count: int, seed: int) -> float:
    rng = np.random.default_rng(seed)
    lo, hi = np.array(prop.lower), np.array(prop.upper)
    x = lo + (hi - lo) * rng.random((count, lo.size))
    mask = torch.zeros(net.output_size, dtype=torch.bool)
    mask[list(prop.forbidden_actions)] = True
    return 100 * violates(torch.from_numpy(net.forward(x)), mask, prop.decision == "argmin").double().mean().item()


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(6))
def test_certified_interval_contains_a_monte_carlo_estimate(seed):
    rng = np.random.default_rng(seed)
    n, outputs = int(rng.integers(2, 6)), int(rng.integers(2, 5))
    net = random_network([n, 16, 16, outputs], seed=seed)
    center, half = rng.uniform(-1, 1, n), rng.uniform(0.05, 1.0, n)
    lower, upper = center - half, center + half
    if seed % 3 == 0:
        lower[0] = upper[0]
    forbidden = tuple(int(a) for a in rng.choice(outputs, size=int(rng.integers(1, outputs)), replace=False))
    prop = Property("random", tuple(lower), tuple(upper), forbidden, "argmin" if seed % 2 else "argmax")
    count = 200_000
    mc = _monte_carlo_pct(net, prop, count, seed)
    margin = 100 * 5 * math.sqrt(0.25 / count)
    for bounds in ("crown", "ibp"):
        res = verify_property(net, prop, exact(bounds=bounds, time_limit=1.0, batch_size=1024))
        assert res.lower_pct - margin <= mc <= res.upper_pct + margin
        assert 0.0 <= res.lower_pct <= res.upper_pct <= 100.0


def test_witness_boxes_are_violating_everywhere():
    lower, upper = _box()
    prop, net = Property("max", lower, upper, (0,)), _maximum()
    res = verify_property(net, prop, exact(witnesses=True, time_limit=20, tolerance_pct=1e-3))
    boxes = res.violating_boxes
    assert boxes.ndim == 3 and boxes.shape[1:] == (2, N) and boxes.shape[0] > 0
    assert np.all(boxes[:, 0] >= np.array(lower)) and np.all(boxes[:, 1] <= np.array(upper))
    t = np.random.default_rng(0).random((boxes.shape[0], 50, N))
    x = boxes[:, None, 0] + (boxes[:, None, 1] - boxes[:, None, 0]) * t
    y = net.forward(x)
    assert np.all(y[..., 0] >= y[..., 1])
    assert verify_property(net, prop, exact()).violating_boxes is None


def _hard() -> tuple[Network, Property]:
    net = random_network([6, 32, 32, 32, 4], seed=5)
    return net, Property("hard", (-1.0,) * 6, (1.0,) * 6, (3,))


def test_time_limit_is_respected(monkeypatch):
    """On a clock that advances 0.1 s per reading, a 0.5 s limit stops the search at its first reading past it."""
    readings = []

    def clock() -> float:
        readings.append(None)
        return 0.1 * len(readings)

    monkeypatch.setattr(verify_module, "time", SimpleNamespace(perf_counter=clock))
    net, prop = _hard()
    res = verify_property(net, prop, exact(time_limit=0.5))
    assert res.stop == "time" and res.status == "bounded" and res.upper_pct - res.lower_pct > 0.0
    # today: start, rate, (now, rate) at 0.2 and 0.4 s elapsed, stop at 0.6 s, the result's reading: 8 in all
    assert 0.5 <= res.seconds <= 0.8 and len(readings) <= 10 and res.boxes > 1


def test_tolerance_stop():
    prop = Property("max", *_box(), (0,))
    loose = verify_property(_maximum(), prop, exact(time_limit=20, tolerance_pct=1.0))
    tight = verify_property(_maximum(), prop, exact(time_limit=20, tolerance_pct=1e-3))
    for res, tol in ((loose, 1.0), (tight, 1e-3)):
        assert res.stop == "tolerance" and res.lower_pct <= 51.0 <= res.upper_pct <= res.lower_pct + tol
    assert loose.boxes < tight.boxes


@pytest.mark.slow
@pytest.mark.slow
def test_memory_cap_evicts_but_stays_sound(monkeypatch):
    """On a clock of 50 ms per reading (the same search on a loaded machine: a 1 s wall budget left 0 boxes evicted
    under load 5), a cap of 64 open boxes evicts and the interval stays sound."""
    readings = []

    def clock() -> float:
        readings.append(None)
        return 0.05 * len(readings)

    monkeypatch.setattr(verify_module, "time", SimpleNamespace(perf_counter=clock))
    net, prop = _hard()
    res = verify_property(net, prop, exact(time_limit=1.0, batch_size=64, max_boxes=64))
    assert res.stats["evicted_boxes"] > 0 and res.stats["open_boxes"] <= 64 and res.status == "bounded"
    mc = _monte_carlo_pct(net, prop, 100_000, 0)
    assert res.lower_pct - 2.0 <= mc <= res.upper_pct + 2.0


@pytest.mark.slow
def test_interrupt_returns_sound_bounds_and_the_rest_get_one_pass():
    net, prop = _hard()
    calls = []

    def progress(lower: float, upper: float) -> None:
        calls.append((lower, upper))
        if len(calls) == 3:
            raise KeyboardInterrupt

    results = verify_properties(net, [prop, Property("next", prop.lower, prop.upper, (1,))],
                                exact(time_limit=20), progress)
    assert [r.stop for r in results] == ["interrupt", "interrupt"]
    assert results[1].boxes == 1 and all(r.lower_pct <= r.upper_pct for r in results)
    assert all(lo <= hi for lo, hi in calls)


@pytest.mark.parametrize(("key", "value"), [
    ("bounds", "zonotope"), ("branching", "random"), ("tolerance_pct", -1.0), ("tolerance_pct", math.nan),
    ("time_limit", 0.0), ("time_limit", math.nan), ("batch_size", 1), ("batch_size", 10.5), ("max_boxes", 0),
    ("witnesses", "yes"), ("batch_size", True), ("semantics", "float16")])
def test_options_are_validated(key, value):
    with pytest.raises(ValueError, match=key):
        VerifyOptions(**{key: value})


def test_the_verifier_leaves_the_process_thread_count_alone():
    """Threads are a process setting (runtime.configure_process), never set and restored per call: vnncomp batch
    verifies on several threads of one process."""
    net = random_network([N, 8, 3], seed=1)
    prop = Property("p", *_box(), (0,))
    original = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        seen: list[int] = []
        verify_property(net, prop, exact(time_limit=0.05), lambda lo, hi: seen.append(torch.get_num_threads()))
        assert seen and set(seen) == {2} and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(original)


def test_commands_default_to_one_thread_and_keep_the_users_choice():
    from crop_verify.runtime import configure_process

    environ: dict[str, str] = {}
    configure_process(environ)
    assert environ["OMP_NUM_THREADS"] == "1"
    environ = {"OMP_NUM_THREADS": "4"}
    configure_process(environ)
    assert environ["OMP_NUM_THREADS"] == "4"


def test_mismatched_inputs_are_rejected():
    with pytest.raises(ValueError, match="inputs"):
        verify_property(random_network([3, 4, 2]), Property("p", (0.0,) * 4, (1.0,) * 4, (0,)))
    with pytest.raises(ValueError, match="out of range"):
        verify_property(random_network([3, 4, 2]), Property("p", (0.0,) * 3, (1.0,) * 3, (5,)))


def test_rounding_helpers():
    assert rounded_down_sum(np.zeros(10)) == 0
    assert 0 < rounded_down_sum(np.full(3, 0.1)) <= 0.3


def test_general_region_with_constants_and_clauses_of_different_lengths():
    """Outputs (x0, x1); unsafe: x0 >= 0.75, or (x1 >= 0.5 and x0 <= 0.25): 1/4 + 1/8 of the unit square."""
    from crop_verify.properties import LinearConstraint, OutputRegion

    net = Network((np.eye(2),), (np.zeros(2),))
    region = OutputRegion(((LinearConstraint((1.0, 0.0), -0.75),),
                           (LinearConstraint((0.0, 1.0), -0.5), LinearConstraint((-1.0, 0.0), 0.25))))
    prop = Property("general", (0.0, 0.0), (1.0, 1.0), unsafe=region)
    res = verify_property(net, prop, exact(time_limit=20))
    assert res.lower_pct <= 37.5 <= res.upper_pct and res.upper_pct - res.lower_pct < 1e-4
    always = OutputRegion((*region.clauses, ()))  # a trailing empty clause always holds
    res = verify_property(net, Property("always", (0.0, 0.0), (1.0, 1.0), unsafe=always), exact())
    assert res.lower_pct == res.upper_pct == 100.0
    never = OutputRegion(((LinearConstraint((0.0, 0.0), -1.0),),))  # 0 >= 1 never holds
    res = verify_property(net, Property("never", (0.0, 0.0), (1.0, 1.0), unsafe=never), exact())
    assert res.lower_pct == res.upper_pct == 0.0 and res.status == "exact"


@pytest.mark.slow
@pytest.mark.parametrize("activation", ["tanh", "sigmoid"])
def test_smooth_networks_certified_interval_contains_a_monte_carlo_estimate(activation):
    """Tanh and sigmoid policies: never affine on a box, so 'exact' only where every box is decided, but the
    interval narrows with splitting and half-space credit and contains 200,000-point Monte Carlo."""
    net = random_network([3, 16, 16, 3], seed=2, scale=1.5, activations=(activation, activation))
    prop = Property("smooth", (-1.0, -1.0, -1.0), (1.0, 1.0, 1.0), (0,))
    count = 200_000
    mc = _monte_carlo_pct(net, prop, count, 0)
    margin = 100 * 5 * math.sqrt(0.25 / count)
    first = verify_property(net, prop, exact(time_limit=0.05, batch_size=64))
    res = verify_property(net, prop, exact(time_limit=3.0, tolerance_pct=0.0))
    assert res.lower_pct - margin <= mc <= res.upper_pct + margin
    assert res.upper_pct - res.lower_pct < first.upper_pct - first.lower_pct
    assert 0.0 < mc < 100.0 and res.status == "bounded"


@pytest.mark.parametrize("seed", [0, *(pytest.param(s, marks=pytest.mark.slow) for s in (1, 2, 3))])
def test_a_decision_run_stops_at_primal_corners_that_are_unsafe(seed):
    """Asked only whether a violation exists (``stop_at_violation``), the search checks each undecided box's
    primal corner in the network and stops at the first unsafe ones, here before any box is certified violating;
    every returned candidate is unsafe. Where nothing is unsafe (a threshold above the maximum) none is returned."""
    from crop_verify.properties import LinearConstraint, OutputRegion
    from crop_verify.registry import Stop

    rng = np.random.default_rng(seed)
    sizes = [3, 16, 16, 2]
    net = Network([rng.normal(size=(o, i)) / np.sqrt(i) for i, o in zip(sizes[:-1], sizes[1:])],
                  [rng.normal(size=o) * 0.3 for o in sizes[1:]])
    x = rng.uniform(-1, 1, (200_000, 3))
    y = net.forward(x)
    top = float((y[:, 0] - y[:, 1]).max())

    def region(threshold: float) -> Property:
        return Property("d", (-1.0,) * 3, (1.0,) * 3,
                        unsafe=OutputRegion(((LinearConstraint((1.0, -1.0), -threshold),),)))

    options = exact(tolerance_pct=0.0, witnesses=True, stop_at_violation=True, time_limit=30.0)
    threshold = top - 0.02 * abs(top)  # a small unsafe region, which the samples found
    result = verify_property(net, region(threshold), options)
    assert result.stop == Stop.VIOLATION and result.candidates is not None and len(result.candidates)
    assert result.stats["violating_boxes"] == 0  # the candidates ended the search, not a certified box
    values = net.forward(result.candidates)
    assert (values[:, 0] - values[:, 1] >= threshold).all()
    assert ((result.candidates >= -1) & (result.candidates <= 1)).all()
    held = verify_property(net, region(top + 1.0), options)
    assert held.candidates is None and held.upper_pct == 0.0


@pytest.mark.slow
def test_a_box_search_run_in_slices_ends_where_one_run_ends():
    """``BoxSearch.run`` goes on from the open boxes: slices of a few milliseconds reach the same proof, after as
    many boxes, as one uninterrupted run (the tree of splits depends only on each box's own bounds)."""
    from crop_verify.properties import LinearConstraint, OutputRegion
    from crop_verify.registry import Stop
    from crop_verify.verify import BoxSearch, _spec

    rng = np.random.default_rng(7)
    sizes = [3, 16, 16, 2]
    net = Network([rng.normal(size=(o, i)) / np.sqrt(i) for i, o in zip(sizes[:-1], sizes[1:])],
                  [rng.normal(size=o) * 0.3 for o in sizes[1:]])
    y = net.forward(rng.uniform(-1, 1, (200_000, 3)))
    prop = Property("held", (-1.0,) * 3, (1.0,) * 3, unsafe=OutputRegion(((LinearConstraint(
        (1.0, -1.0), -float((y[:, 0] - y[:, 1]).max()) - 0.01),),)))
    options = exact(tolerance_pct=0.0, witnesses=True, stop_at_violation=True, batch_size=64)
    whole = BoxSearch.create(net, prop, options, _spec(net, prop, "float64")).run(math.inf)
    sliced = BoxSearch.create(net, prop, options, _spec(net, prop, "float64"))
    runs = 0
    while (result := sliced.run(0.002)).stop == Stop.TIME:
        runs += 1
    assert whole.stop == result.stop == Stop.DECIDED and whole.upper_pct == result.upper_pct == 0.0
    assert runs > 3 and result.boxes == whole.boxes > 20
