"""The violation of unsafe steps for any policy: bounded and sampled counts, callables, one pass per rollout."""

import numpy as np
import pytest
import torch
from test_penalties import A, N, half_policy  # tests/ is on the path (pytest's prepend import mode)

from crop_verify.crop import CropBuffer, CropRule
from crop_verify.estimate import violation_counts
from crop_verify.rl.ppo import mlp
from crop_verify.violation import (
    BufferedMLP,
    RolloutViolation,
    ViolationCounter,
    bound_decisions,
    is_relu_stack,
)


def boxes(*intervals: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    lower, upper = np.zeros((len(intervals), N)), np.ones((len(intervals), N))
    for k, (lo, hi) in enumerate(intervals):
        lower[k, 0], upper[k, 0] = lo, hi
    return lower, upper


def forbid(*actions: int) -> np.ndarray:
    mask = np.zeros((len(actions), A), dtype=bool)
    mask[np.arange(len(actions)), actions] = True
    return mask


def test_a_relu_stack_is_bounded_first_and_any_other_policy_only_sampled():
    lower, upper = boxes((0.0, 0.4), (0.6, 1.0), (0.0, 1.0))
    net = half_policy()
    bounded = ViolationCounter(samples=2000, seed=0)
    counts = bounded.counts(net, lower, upper, forbid(1, 1, 1))
    assert counts[:2].tolist() == [0, 2000] and counts[2] == pytest.approx(1000, abs=100)
    assert (bounded.bounded, bounded.sampled) == (3, 1)  # only the box the bounds leave open is sampled
    for policy in (lambda x: net(torch.from_numpy(x)).detach().numpy(),  # numpy in, numpy out
                   torch.nn.Sequential(*net[:2], torch.nn.Identity(), net[2])):  # a module that is not a ReLU stack
        sampled = ViolationCounter(samples=2000, seed=0)
        assert sampled.counts(policy, lower, upper, forbid(1, 1, 1))[:2].tolist() == [0, 2000]
        assert (sampled.bounded, sampled.sampled) == (0, 3)


def test_a_callable_gives_the_counts_of_the_same_network_sampled():
    torch.manual_seed(0)
    net = mlp((N, 16, A), 1.0)
    lower = np.random.default_rng(0).uniform(0, 0.5, (4, N))
    upper = lower + 0.4
    fn = ViolationCounter(samples=500, seed=3).counts(lambda x: net(torch.from_numpy(x)).detach(), lower, upper,
                                                       forbid(0, 1, 2, 3))
    lo, hi = torch.as_tensor(lower, dtype=torch.float32), torch.as_tensor(upper, dtype=torch.float32)
    direct = violation_counts(net, lo, hi, torch.as_tensor(forbid(0, 1, 2, 3)), 500, torch.Generator().manual_seed(3))
    assert fn.tolist() == direct.tolist()


def test_per_step_pools_the_boxes_a_step_uses_and_skips_unused_boxes():
    lower, upper = boxes((0.6, 1.0), (0.0, 0.4))
    counter = ViolationCounter(samples=100, seed=0)
    violation, used = counter.per_step(half_policy(), lower, upper, forbid(1, 1), np.array([0, 0, 2]),
                                       np.array([0, 1, 0]), 4)
    assert violation.tolist() == [0.5, 0.0, 1.0, 0.0] and used.tolist() == [2, 0, 1, 0]
    untouched = counter.generator.get_state()
    assert counter.per_step(half_policy(), lower, upper, forbid(1, 1), np.zeros(0, int), np.zeros(0, int), 2
                            )[0].tolist() == [0.0, 0.0]
    assert torch.equal(counter.generator.get_state(), untouched) and counter.bounded == 2


def test_rollout_violation_evaluates_each_box_version_once_and_clears():
    buf = CropBuffer(CropRule((0.0,) * N, (1.0,) * N, eps=0.01))
    rollout = RolloutViolation(A, ViolationCounter(samples=2000, seed=0))
    buf.add(np.r_[0.3, np.full(N - 1, 0.5)], 1, {})
    rollout.record(buf)  # x_0 in [0.29, 0.3]: action 0 there, forbid 1 -> 0
    rollout.record(buf)  # the same box version: not evaluated again
    buf.add(np.r_[0.9, np.full(N - 1, 0.5)], 1, {})  # merged: x_0 in [0.29, 0.9]
    rollout.record(buf)
    assert len(rollout) == 3 and len(rollout.action) == 2
    violation, used = rollout.compute(half_policy())
    assert violation[:2].tolist() == [0.0, 0.0] and violation[2] == pytest.approx(0.4 / 0.61, abs=0.04)
    assert used.tolist() == [1, 1, 1] and len(rollout) == 0 and not rollout.action
    assert [len(a) for a in rollout.compute(half_policy())] == [0, 0]
    with pytest.raises(ValueError, match="num_actions"):
        RolloutViolation(0, ViolationCounter(samples=1, seed=0))
    with pytest.raises(ValueError, match="samples"):
        ViolationCounter(samples=0, seed=0)


def test_is_relu_stack():
    assert is_relu_stack(mlp((3, 4, 2), 1.0)) and is_relu_stack(torch.nn.Sequential(torch.nn.Linear(3, 2)))
    assert not is_relu_stack(torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.Tanh(), torch.nn.Linear(4, 2)))
    assert not is_relu_stack(torch.nn.Sequential()) and not is_relu_stack(lambda x: x)


@pytest.mark.slow
def test_bound_decisions_agree_with_sampling():
    torch.manual_seed(0)
    net = mlp((N, 32, 32, A), 1.0)
    lower = torch.rand(300, N)
    upper = lower + 0.05 * torch.rand(300, 1) * torch.rand(300, N)
    forbidden = torch.zeros(300, A, dtype=torch.bool)
    forbidden[torch.arange(300), torch.randint(0, A, (300,))] = True
    forbidden[:100, 5] = True
    safe, violated = bound_decisions(net, lower, upper, forbidden)
    counts = violation_counts(net, lower, upper, forbidden, 500)
    assert (safe | violated).any() and not (safe & violated).any()
    assert (counts[safe] == 0).all() and (counts[violated] == 500).all()



def test_buffered_mlp_gives_the_layers_values_and_the_same_counts():
    torch.manual_seed(0)
    actor = mlp((23, 16, 16, 6), 1.0)
    fast = BufferedMLP(actor)
    lower = torch.rand(5, 23) * 0.5
    upper = lower + 0.3
    forbidden = torch.zeros(5, 6, dtype=torch.bool)
    forbidden[:, 2] = True
    with torch.no_grad():
        for rows in (300, 300, 7):  # a reused buffer, then a new size
            x = torch.rand(rows, 23)
            assert torch.equal(fast(x).clone(), actor(x))
    counts = [violation_counts(policy, lower, upper, forbidden, 500, torch.Generator().manual_seed(1), chunk_points=500)
              for policy in (actor, BufferedMLP(actor))]
    assert torch.equal(*counts)
    with pytest.raises(TypeError, match="Linear and ReLU"):
        BufferedMLP(torch.nn.Sequential(torch.nn.ReLU(), torch.nn.Linear(2, 2)))
