"""alpha-CROWN refinement of a decision search: sound bounds that are never looser than CROWN's, and decisions that
agree with exhaustive evaluation of small networks."""


import numpy as np
import pytest
import torch

from crop_verify.bounds import BoundNet, crown, refine
from crop_verify.network import Network
from crop_verify.properties import LinearConstraint, OutputRegion, Property
from crop_verify.registry import Stop
from crop_verify.verify import BoxSearch, VerifyOptions, _spec


def deep_net(seed: int, inputs: int = 2, width: int = 12) -> Network:
    rng = np.random.default_rng(seed)
    sizes = [inputs, width, width, width, 3]
    return Network([rng.normal(size=(o, i)) / np.sqrt(i) for i, o in zip(sizes[:-1], sizes[1:])],
                   [rng.normal(size=o) * 0.3 for o in sizes[1:]])


def y0_leads(net: Network, threshold: float, inputs: int = 2) -> Property:
    """Unsafe: ``y0 - y1 >= threshold`` and ``y0 - y2 >= threshold`` on [-1, 1]^inputs (one group of two rows)."""
    return Property("lead", (-1.0,) * inputs, (1.0,) * inputs, unsafe=OutputRegion(((
        LinearConstraint((1.0, -1.0, 0.0), -threshold), LinearConstraint((1.0, 0.0, -1.0), -threshold)),)))


def grid_top(net: Network, n: int = 701) -> tuple[float, float]:
    """The largest ``min(y0 - y1, y0 - y2)`` on an n x n grid of [-1, 1]^2, and a bound on how far the true maximum
    can be above it (the larger row's Lipschitz bound times half the grid's diagonal spacing)."""
    t = np.linspace(-1.0, 1.0, n)
    y = net.forward(np.stack(np.meshgrid(t, t), -1).reshape(-1, 2))
    slack = 0.0
    for other in (1, 2):
        lipschitz = np.abs(net.weights[-1][0] - net.weights[-1][other])
        for w in net.weights[-2::-1]:
            lipschitz = lipschitz @ np.abs(w)
        slack = max(slack, float(lipschitz.sum() * (t[1] - t[0])))
    return float(np.minimum(y[:, 0] - y[:, 1], y[:, 0] - y[:, 2]).max()), slack


@pytest.mark.parametrize("seed", [0, 1])
def test_refined_bounds_hold_at_sampled_points_and_are_never_looser_than_crown(seed, monkeypatch):
    """On boxes of many sizes of a deep random network the refined upper bounds and upper linear functions are above
    every sampled output, at most CROWN's everywhere, and below them somewhere (every open box refined)."""
    monkeypatch.setattr(refine, "MIN_BOXES", 1)
    monkeypatch.setattr(refine, "BANDS", (1e9,))
    net = deep_net(seed, inputs=4)
    prop = y0_leads(net, 0.0, inputs=4)
    spec = _spec(net, prop)
    bnet = BoundNet.from_network(net, np.array(prop.lower), np.array(prop.upper), spec.matrix, spec.offset)
    gen = torch.Generator().manual_seed(seed)
    lo = torch.rand(96, 4, generator=gen, dtype=torch.float64) * 0.8
    hi = lo + torch.rand(96, 1, generator=gen, dtype=torch.float64) * (1 - lo)
    with torch.inference_mode():
        plain = [crown(bnet, lo[:48], hi[:48]), crown(bnet, lo[48:], hi[48:])]
        refined = refine.Refiner(bnet, spec.groups, spec.rows)(plain, [lo[:48], lo[48:]], [hi[:48], hi[48:]])
    upper, upper_a, upper_c = (torch.cat([getattr(b, f) for b in refined]) for f in ("upper", "upper_A", "upper_c"))
    crown_upper = torch.cat([b.upper for b in plain])
    u = lo[:, None] + (hi - lo)[:, None] * torch.rand(96, 400, 4, generator=gen, dtype=torch.float64)
    f = bnet.forward(u.reshape(-1, 4)).reshape(96, 400, -1)
    tol = 1e-12 * (1 + float(f.abs().max()))
    assert torch.all(f <= upper[:, None] + tol)
    assert torch.all(f <= torch.einsum("bmd,bsd->bsm", upper_a, u) + upper_c[:, None] + tol)
    assert torch.all(upper <= crown_upper) and torch.any(upper < crown_upper - 1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(8))
def test_decisions_with_refinement_agree_with_the_grid(seed, monkeypatch):
    """Never unsat where the grid has an unsafe point; unsat where the unsafe region is empty with room to spare; and
    the refinement did refine there, and proved boxes safe that CROWN had left open."""
    monkeypatch.setattr(refine, "MIN_BOXES", 1)
    net = deep_net(seed)
    top, slack = grid_top(net)
    options = VerifyOptions(tolerance_pct=0.0, witnesses=True, stop_at_violation=True, time_limit=60.0)
    violated = y0_leads(net, top - 1e-6)
    result = BoxSearch.create(net, violated, options, _spec(net, violated)).run(60.0)
    assert result.stop == Stop.VIOLATION and result.upper_pct > 0
    held = y0_leads(net, top + slack + 1e-3)
    search = BoxSearch.create(net, held, options, _spec(net, held))
    result = search.run(60.0)
    assert result.stop == Stop.DECIDED and result.upper_pct == 0.0
    assert search.refine is not None and float(search.refine.refined.sum()) > 0 and float(search.refine.safe.sum()) > 0
