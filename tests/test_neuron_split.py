"""Neuron-splitting branch and bound against exhaustive evaluation of small networks on a fine grid."""

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from crop_verify import neuron_split
from crop_verify.bounds import BoundNet, alpha_crown, crown
from crop_verify.bounds.linear import optimise
from crop_verify.network import Network


def small_net(seed: int, width: int = 10) -> Network:
    rng = np.random.default_rng(seed)
    sizes = [2, width, width, 2]
    return Network([rng.normal(size=(o, i)) / np.sqrt(i) for i, o in zip(sizes[:-1], sizes[1:])],
                   [rng.normal(size=o) * 0.3 for o in sizes[1:]])


def grid_max(net: Network, n: int = 401) -> tuple[float, float]:
    """The largest ``y0 - y1`` on an n x n grid of [-1, 1]^2 and a bound on how far the true maximum can be above
    it (a Lipschitz bound of the difference times half the grid's diagonal spacing)."""
    t = np.linspace(-1.0, 1.0, n)
    x = np.stack(np.meshgrid(t, t), -1).reshape(-1, 2)
    y = net.forward(x)
    lipschitz = np.abs(net.weights[-1][0] - net.weights[-1][1])
    for w in net.weights[-2::-1]:
        lipschitz = lipschitz @ np.abs(w)
    return float((y[:, 0] - y[:, 1]).max()), float(lipschitz.sum() * (t[1] - t[0]))


def bound_net(net: Network, threshold: float) -> BoundNet:
    """The property "y0 - y1 >= threshold is reachable" on [-1, 1]^2 (one clause, one row)."""
    return BoundNet.from_network(net, -np.ones(2), np.ones(2), np.array([[1.0, -1.0]]), np.array([-threshold]))


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(12))
def test_never_proves_a_property_that_the_grid_violates(seed):
    net = small_net(seed)
    top, _ = grid_max(net)
    result = neuron_split.prove(bound_net(net, top - 1e-6), 1, 1, time_limit=math.inf, max_domains=100)
    assert not result.proved


@pytest.mark.parametrize("seed", [3, 4, *(pytest.param(s, marks=pytest.mark.slow) for s in (0, 1, 2, 5))])
def test_a_violated_property_ends_in_a_counterexample_that_is_one(seed):
    """The search checks its candidates (its bounds' maximising corners, polished by gradient where a domain cannot
    be split further) in the network: it ends in one, and what it returns is unsafe (seeds 0, 1, 2 and 5 after
    2,200-2,600 domains)."""
    net = small_net(seed)
    top, slack = grid_max(net)
    threshold = top - slack - 0.05  # the grid has points inside the unsafe region
    result = neuron_split.prove(bound_net(net, threshold), 1, 1, time_limit=math.inf, max_domains=5000)
    assert result.stop == "counterexample" and not result.proved
    u = result.witnesses.numpy()
    assert ((u >= 0) & (u <= 1)).all()
    y = net.forward(bound_net(net, threshold).to_input(u))
    assert (y[:, 0] - y[:, 1] >= threshold).all()


@pytest.mark.slow
def test_a_resumed_search_is_the_same_search():
    """``ReluSearch.run`` in slices of one batch each ends where one uninterrupted run ends, after as many domains."""
    net = small_net(4)
    top, slack = grid_max(net)
    bnet = bound_net(net, top + slack + 1e-6)
    whole = neuron_split.ReluSearch(bnet, 1, 1, max_domains=60).run(math.inf)
    search = neuron_split.ReluSearch(bnet, 1, 1, max_domains=60)
    result = search.run(0.0)
    while result.stop == "time":
        result = search.run(0.0)
    assert (result.stop, result.proved, result.domains) == (whole.stop, whole.proved, whole.domains)
    assert search.run(math.inf) == result  # a finished search returns its end


@pytest.mark.slow
def test_proves_properties_that_hold_with_room_to_spare_and_never_wrongly():
    proved = 0
    for seed in range(12):
        net = small_net(seed)
        top, slack = grid_max(net)
        holds = top + slack + 1e-6  # above the true maximum: the property holds
        result = neuron_split.prove(bound_net(net, holds), 1, 1, time_limit=math.inf, max_domains=150)
        proved += result.proved
        assert result.stop in ("proved", "stuck", "domains")
    assert proved >= 3  # not complete (affine domains need the split terms optimised to the LP optimum)


def test_an_empty_domain_counts_as_safe():
    """A domain whose fixed phase contradicts its bounds holds no input: it is safe whatever the output rows say."""
    net = small_net(3)
    bnet = bound_net(net, -1e9)  # every point is unsafe
    ones = torch.ones(2, 2, dtype=torch.float64)
    with torch.inference_mode():
        free = crown(bnet, torch.zeros_like(ones), ones)
        lo = free.pre_lower[0][0]
        dead = int(torch.argmin(free.pre_upper[0][0]))
        states = torch.zeros(2, sum(w.shape[0] for w in net.weights[:-1]), dtype=torch.int8)
        states[0, dead] = 1  # active, but ...
        b = crown(bnet, torch.zeros_like(ones), ones, neuron_split._known(bnet, states))
    safe, _, _ = neuron_split.assess(b, 1, 1)
    assert float(free.pre_upper[0][0, dead]) < 0 or not bool(safe[0])  # ... only empty if its upper bound is < 0
    assert not bool(safe[1]) and bool(lo.numel())


@pytest.mark.parametrize("seed", [0, *(pytest.param(s, marks=pytest.mark.slow) for s in range(1, 6))])
def test_alpha_crown_is_sound_and_at_least_as_tight_as_crown(seed):
    gen = torch.Generator().manual_seed(seed)
    net = small_net(seed, width=16)
    bnet = BoundNet.from_network(net, -np.ones(2), np.ones(2), np.array([[1.0, -1.0], [0.0, 1.0]]), np.zeros(2))
    lo = torch.rand(8, 2, generator=gen, dtype=torch.float64) * 0.5
    hi = lo + 0.5
    with torch.inference_mode():
        plain, optimised = crown(bnet, lo, hi), alpha_crown(bnet, lo, hi, iterations=10)
    assert bool((optimised.lower >= plain.lower).all()) and bool((optimised.upper <= plain.upper).all())
    u = lo[:, None, :] + (hi - lo)[:, None, :] * torch.rand(8, 4000, 2, generator=gen, dtype=torch.float64)
    f = bnet.forward(u.reshape(-1, 2)).reshape(8, 4000, 2)
    assert bool((f >= optimised.lower[:, None, :]).all()) and bool((f <= optimised.upper[:, None, :]).all())
    assert float((optimised.upper - optimised.lower).sum()) < float((plain.upper - plain.lower).sum())


def clause_search(net: Network, above: float, below: float) -> neuron_split.GroupSearch:
    """Two clauses, searched one at a time: "y0 - y1 >= above" or "y1 - y0 >= -below" (i.e. y0 - y1 <= below)."""
    matrix, offset = np.array([[1.0, -1.0], [-1.0, 1.0]]), np.array([-above, below])
    both = BoundNet.from_network(net, -np.ones(2), np.ones(2), matrix, offset)
    ones = torch.ones(1, 2, dtype=torch.float64)
    with torch.inference_mode():
        root, warm = optimise(both, torch.zeros_like(ones), ones)
    rows = lambda r: BoundNet.from_network(net, -np.ones(2), np.ones(2), matrix[r.numpy()], offset[r.numpy()])  # noqa: E731
    return neuron_split.GroupSearch.create(root, warm, 2, 1, rows)


def grid_min(net: Network, n: int = 401) -> float:
    t = np.linspace(-1.0, 1.0, n)
    y = net.forward(np.stack(np.meshgrid(t, t), -1).reshape(-1, 2))
    return float((y[:, 0] - y[:, 1]).min())


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(1, 9))
def test_clause_by_clause_search_proves_only_what_holds_and_its_counterexamples_are_ones(seed):
    """``GroupSearch``: with both clauses out of reach (by 0.05 beyond the grid's bound) it never ends in a
    counterexample (seeds 1 and 7 end proved, the others stuck: the search is not complete); with the second
    clause reachable on the grid it ends in a counterexample, and every point it returns satisfies that clause."""
    net = small_net(seed)
    top, slack = grid_max(net)
    low = grid_min(net)
    search = clause_search(net, top + slack + 0.05, low - slack - 0.05)
    held = search.run(math.inf)
    assert held.stop in ("proved", "stuck", "domains") and held.witnesses is None
    assert held.proved or seed not in (1, 7)
    assert search.status().startswith("2 of 2" if held.proved else "") and (held.proved or held.stop in search.status())
    violated = clause_search(net, top + slack + 0.05, low + slack + 0.05).run(math.inf)
    assert violated.stop == "counterexample" and not violated.proved
    unit = BoundNet.from_network(net, -np.ones(2), np.ones(2), np.eye(2), np.zeros(2))
    y = net.forward(unit.to_input(violated.witnesses.numpy()))
    assert (y[:, 0] - y[:, 1] <= low + slack + 0.05).all()


def test_a_warm_start_never_makes_a_bound_unsound():
    """alpha-CROWN started from any parameters, even outside [0, 1] and negative betas, still bounds every sampled
    output: the start only moves the optimisation (soundness rests on the final recomputation)."""
    gen = torch.Generator().manual_seed(0)
    net = small_net(5, width=16)
    bnet = BoundNet.from_network(net, -np.ones(2), np.ones(2), np.array([[1.0, -1.0], [0.0, 1.0]]), np.zeros(2))
    lo = torch.rand(6, 2, generator=gen, dtype=torch.float64) * 0.5
    hi = lo + 0.5
    hidden = sum(w.shape[0] for w in net.weights[:-1])
    warm = (torch.rand(4, 6, hidden, generator=gen) * 5 - 2, torch.rand(4, 6, hidden, generator=gen) * 6 - 3)
    with torch.inference_mode():
        b, ended = optimise(bnet, lo, hi, iterations=3, warm=warm)
    assert ended[0].shape == warm[0].shape and float(ended[0].min()) >= 0 and float(ended[0].max()) <= 1
    u = lo[:, None, :] + (hi - lo)[:, None, :] * torch.rand(6, 4000, 2, generator=gen, dtype=torch.float64)
    f = bnet.forward(u.reshape(-1, 2)).reshape(6, 4000, 2)
    assert bool((f >= b.lower[:, None, :]).all()) and bool((f <= b.upper[:, None, :]).all())


def test_the_pool_keeps_every_domain_it_is_given_until_taken():
    """``_Pool``: after random takes and additions it holds exactly the rows added and not taken (as a multiset),
    each column's row still beside the other columns' row of the same domain."""
    gen = torch.Generator().manual_seed(0)
    ids = torch.arange(5)
    pool = neuron_split._Pool((ids, ids.double() * 10, ids[:, None].expand(5, 3).clone()))
    model, next_id = set(range(5)), 5
    for _ in range(200):
        if len(pool) and torch.rand(1, generator=gen) < 0.5:
            k = int(torch.randint(1, len(pool) + 1, (1,), generator=gen))
            idx = torch.randperm(len(pool), generator=gen)[:k]
            taken = pool.take(idx)
            assert (taken[1] == taken[0].double() * 10).all() and (taken[2] == taken[0][:, None]).all()
            model -= set(taken[0].tolist())
        else:
            k = int(torch.randint(1, 40, (1,), generator=gen))
            new = torch.arange(next_id, next_id + k)
            pool.add((new, new.double() * 10, new[:, None].expand(k, 3).clone()))
            model |= set(new.tolist())
            next_id += k
        assert sorted(pool.column(0).tolist()) == sorted(model)
        assert (pool.column(1) == pool.column(0).double() * 10).all()


def test_an_unstable_neuron_hidden_from_the_rows_is_still_split():
    """A domain is "stuck" only when no unstable ReLU is left: one whose coefficient in the rows is 0 (a later
    ReLU's slope 0 hides it) is split by its gap instead of ending the search."""
    gap = (torch.tensor([[0.0, 0.5, 0.2]], dtype=torch.float64),)
    coef = (torch.tensor([[[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]], dtype=torch.float64),)  # lower row, then upper
    b = SimpleNamespace(gap=gap, relu_coef=coef)
    need = torch.tensor([[True]])
    assert neuron_split.pick_neurons(b, need, torch.zeros(1, 3, dtype=torch.int8)).tolist() == [1]
    assert neuron_split.pick_neurons(b, need, torch.tensor([[0, 1, -1]], dtype=torch.int8)).tolist() == [-1]
    weighted = SimpleNamespace(gap=gap, relu_coef=(torch.tensor([[[0.0, 0.0, 0.0], [0.0, 0.1, 1.0]]],
                                                                dtype=torch.float64),))
    assert neuron_split.pick_neurons(weighted, need, torch.zeros(1, 3, dtype=torch.int8)).tolist() == [2]


def test_a_clause_whose_rows_fail_only_together_is_proved_at_the_root():
    """Outputs (0.45, x, 1 - x) on x in [0, 1], unsafe where output 0 is the largest (two rows, one clause): no
    single row's bound is below 0 on the box, their average is -0.05 everywhere (``bounds.conjunction``)."""
    net = Network((np.array([[1.0], [-1.0]]), np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])),
                  (np.array([0.0, 1.0]), np.array([0.45, 0.0, 0.0])))
    bnet = BoundNet.from_network(net, np.zeros(1), np.ones(1), np.array([[1.0, -1.0, 0.0], [1.0, 0.0, -1.0]]),
                                 np.zeros(2))
    ones = torch.ones(1, 1, dtype=torch.float64)
    with torch.inference_mode():
        b = crown(bnet, torch.zeros_like(ones), ones)
    assert bool((b.upper > 0).all())  # neither row alone
    safe, _, _ = neuron_split.assess(b, 1, 2)
    assert bool(safe[0])
    assert neuron_split.prove(bnet, 1, 2, time_limit=math.inf, max_domains=10).proved
