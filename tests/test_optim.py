"""optim.Adam: the update of torch.optim.Adam bit for bit, and state dicts that pass between them."""

import pytest
import torch

from crop_verify.optim import Adam


def _model(seed: int) -> torch.nn.Module:
    torch.manual_seed(seed)
    return torch.nn.Sequential(torch.nn.Linear(5, 16), torch.nn.Tanh(), torch.nn.Linear(16, 3))


def _train(model: torch.nn.Module, opt, steps: int, seed: int = 0) -> None:
    gen = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        x = torch.randn(32, 5, generator=gen)
        opt.zero_grad()
        (model(x) ** 2).mean().backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 0.5)
        opt.step()


@pytest.mark.slow  # torch.optim.Adam imports torch's compiler: seconds
@pytest.mark.parametrize("foreach", [True, False])
def test_the_same_parameters_as_torch_adam_bit_for_bit(foreach):
    ours, theirs = _model(0), _model(0)
    opt_ours = Adam(list(ours.parameters()), lr=3e-3, eps=1e-5)
    opt_theirs = torch.optim.Adam(theirs.parameters(), lr=3e-3, eps=1e-5, foreach=foreach)
    for steps in (1, 7, 30):
        _train(ours, opt_ours, steps, seed=steps)
        _train(theirs, opt_theirs, steps, seed=steps)
        for group in (opt_ours.param_groups, opt_theirs.param_groups):
            group[0]["lr"] *= 0.5  # a schedule
        assert all(torch.equal(a, b) for a, b in zip(ours.parameters(), theirs.parameters()))
    mine = Adam(list(_model(1).parameters()), lr=1.0)
    mine.load_state_dict(opt_theirs.state_dict())  # torch's checkpoint into ours ...
    assert mine.steps == 38 and all(torch.equal(a, b["exp_avg"]) for a, b in
                                    zip(mine.exp_avg, opt_theirs.state_dict()["state"].values()))
    back = torch.optim.Adam(_model(1).parameters(), lr=1.0)
    back.load_state_dict(opt_ours.state_dict())  # ... and ours into torch's
    assert back.param_groups[0]["lr"] == opt_ours.param_groups[0]["lr"]


def test_state_round_trip_continues_the_same_run():
    a, b = _model(0), _model(0)
    opt_a = Adam(list(a.parameters()), lr=1e-2)
    _train(a, opt_a, 5)
    b.load_state_dict(a.state_dict())
    opt_b = Adam(list(b.parameters()), lr=0.0)
    opt_b.load_state_dict(opt_a.state_dict())
    _train(a, opt_a, 3, seed=9)
    _train(b, opt_b, 3, seed=9)
    assert all(torch.equal(x, y) for x, y in zip(a.parameters(), b.parameters()))
    with pytest.raises(ValueError, match="parameters"):
        Adam(list(a.parameters())[:2], lr=1.0).load_state_dict(opt_a.state_dict())


def test_explicit_gradients_and_untouched_parameters():
    p, q = torch.nn.Parameter(torch.ones(3)), torch.nn.Parameter(torch.ones(2))
    opt = Adam([p, q], lr=0.1)
    opt.step([torch.tensor([1.0, -1.0, 0.0]), None])
    assert torch.allclose(p.detach(), torch.tensor([0.9, 1.1, 1.0])) and torch.equal(q.detach(), torch.ones(2))
