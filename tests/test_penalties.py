"""Penalties per method (cost, hard-coded violation by containment, CROP buffer violation), the constraint hook and
the Lagrange update."""

import numpy as np
import pytest
import torch

from crop_verify.crop import CropBuffer, CropRule
from crop_verify.properties import Property, PropertySet
from crop_verify.rl.penalties import Constraint, CostPenalty, CropViolation, HardcodedViolation, Lagrange, Penalty
from crop_verify.rl.ppo import mlp

N, A = 23, 6


def constant_policy(action: int) -> torch.nn.Sequential:
    """A ReLU network whose argmax is ``action`` everywhere (its last bias decides)."""
    net = mlp((N, 8, A), 1.0)
    with torch.no_grad():
        net[-1].weight.zero_()
        net[-1].bias.zero_()
        net[-1].bias[action] = 1.0
    return net


def half_policy() -> torch.nn.Sequential:
    """Argmax is action 0 where x_0 < 0.5, else action 1."""
    net = mlp((N, 1, A), 1.0)
    with torch.no_grad():
        net[0].weight.zero_()
        net[0].weight[0, 0] = 1.0
        net[0].bias.zero_()
        net[-1].weight.zero_()
        net[-1].weight[1, 0] = 2.0
        net[-1].bias.fill_(-10.0)
        net[-1].bias[0] = 1.0
        net[-1].bias[1] = 0.0
    return net


def box(lo: float, hi: float, forbidden: tuple[int, ...], name: str) -> Property:
    lower, upper = [0.0] * N, [1.0] * N
    lower[0], upper[0] = lo, hi
    return Property(name, tuple(lower), tuple(upper), forbidden)


def test_cost_penalty_and_no_penalty():
    costs = np.array([[0.0, 1.0], [1.0, 0.0]])
    assert CostPenalty(2.5).penalties(constant_policy(0), costs)[0].tolist() == [[0.0, 2.5], [2.5, 0.0]]
    assert not Penalty().penalties(constant_policy(0), costs)[0].any()


def test_hardcoded_violation_uses_only_the_properties_containing_the_state():
    props = PropertySet(N, A, (box(0.0, 0.3, (0,), "left"), box(0.2, 1.0, (1,), "right")))
    pen = HardcodedViolation(coef=2.0, samples=200, seed=0, properties=props)
    x = np.full(N, 0.5)
    pen.record(0, 0, np.r_[0.1, x[1:]], None)   # in "left" only: policy says 0 -> violates everywhere
    pen.record(1, 1, np.r_[0.25, x[1:]], None)  # in both: left violated fully, right: action 0 everywhere -> 0
    pen.record(2, 0, np.r_[1.5, x[1:]], None)   # in none: penalty 0
    out, stats = pen.penalties(constant_policy(0), np.ones((3, 2)))
    assert out.tolist() == [[2.0, 0.0], [0.0, 1.0], [0.0, 0.0]]
    assert stats["properties_used"] == pytest.approx(1.0)  # (1 + 2 + 0) / 3
    assert stats["mean_violation"] == pytest.approx(100 * 1.5 / 3)
    assert pen.penalties(constant_policy(0), np.ones((3, 2)))[0].sum() == 0  # cleared after the rollout


def test_hardcoded_violation_is_the_sampled_share():
    props = PropertySet(N, A, (box(0.0, 1.0, (1,), "all"),))
    pen = HardcodedViolation(coef=1.0, samples=4000, seed=0, properties=props)
    pen.record(0, 0, np.full(N, 0.5), None)
    out, _ = pen.penalties(half_policy(), np.ones((1, 1)))
    assert out[0, 0] == pytest.approx(0.5, abs=0.03)


def test_crop_violation_uses_the_buffer_at_each_unsafe_step():
    rule = CropRule((0.0,) * N, (1.0,) * N, eps=0.01)
    buf = CropBuffer(rule)
    pen = CropViolation(coef=1.0, samples=100, seed=0, num_actions=A)
    policy = constant_policy(2)
    buf.add(np.full(N, 0.5), 2, {})
    pen.record(0, 0, np.full(N, 0.5), buf)  # buffer: forbid 2 -> violated everywhere
    buf.add(np.r_[0.05, np.full(N - 1, 0.5)], 3, {})
    pen.record(1, 0, np.full(N, 0.5), buf)  # buffer: forbid 2 (violated), forbid 3 (never) -> 0.5
    out, stats = pen.penalties(policy, np.ones((2, 1)))
    assert out[:, 0].tolist() == [1.0, 0.5]
    assert stats["properties_used"] == 1.5 and stats["mean_violation"] == 75.0


def test_crop_violation_snapshots_a_property_before_and_after_a_merge():
    rule = CropRule((0.0,) * N, (1.0,) * N, eps=0.01)
    buf = CropBuffer(rule)
    pen = CropViolation(coef=1.0, samples=2000, seed=0, num_actions=A)
    buf.add(np.r_[0.3, np.full(N - 1, 0.5)], 1, {})
    pen.record(0, 0, None, buf)  # x_0 in [0.29, 0.3]: action 0 there, forbid 1 -> 0
    buf.add(np.r_[0.9, np.full(N - 1, 0.5)], 1, {})  # merged: x_0 in [0.29, 0.9]
    pen.record(1, 0, None, buf)
    out, _ = pen.penalties(half_policy(), np.ones((2, 1)))
    assert out[0, 0] == 0.0
    assert out[1, 0] == pytest.approx(0.4 / 0.61, abs=0.04)
    assert (pen.counter.bounded, pen.counter.sampled) == (2, 1)  # the first box bounded, the merged one sampled


@pytest.mark.slow
def test_lagrange_rises_above_the_limit_falls_below_and_stays_non_negative():
    lag = Lagrange(init=0.001, lr=0.1, limit=5.0)
    lag.update(15.0)
    assert lag.value == pytest.approx(0.101)  # Adam's first step: lr in the direction of the violation
    lag.update(100.0)
    assert 0.101 < lag.value < 0.31
    values = []
    for _ in range(60):  # below the limit: once Adam's momentum turns, lambda falls to 0 and stays there
        lag.update(0.0)
        values.append(lag.value)
    assert min(values) >= 0.0 and values[-1] == 0.0 and max(values) > values[0]
    lag.update(float("nan"))  # no finished episode: unchanged
    assert lag.value == 0.0


def test_lagrange_state_round_trip():
    lag = Lagrange(init=0.5, lr=0.1, limit=5.0)
    lag.update(10.0)
    other = Lagrange(init=0.0, lr=0.1, limit=5.0)
    other.load_state_dict(lag.state_dict())
    lag.update(10.0)
    other.update(10.0)
    assert other.value == pytest.approx(lag.value, rel=1e-12)


def test_lagrange_actor_advantage():
    lag = Lagrange(init=1.0, lr=0.1, limit=0.0)
    adv = lag.actor_advantage(torch.tensor([2.0, 0.0]), torch.tensor([1.0, -2.0]))
    assert adv.tolist() == [0.5, 1.0]


def test_no_constraint_leaves_the_update_as_it_was():
    none = Constraint()
    adv = torch.tensor([2.0, -1.0])
    assert none.actor_advantage(adv, torch.tensor([5.0, 5.0])) is adv
    none.after_update([3.0, 4.0])
    assert not none.cost_critic and none.metrics() == {} and none.state_dict() is None
    none.load_state_dict(None)  # a checkpoint's ``lagrange`` entry of a method without a constraint


def test_lagrange_as_the_trainer_s_constraint():
    lag, reference = Lagrange(init=0.5, lr=0.1, limit=5.0), Lagrange(init=0.5, lr=0.1, limit=5.0)
    assert lag.cost_critic and lag.metrics() == {"lambda": 0.5}
    lag.after_update([])  # no episode ended in the rollout: unchanged
    assert lag.value == 0.5
    lag.after_update([8.0, 12.0])  # the mean cost of the episodes that ended
    reference.update(10.0)
    assert lag.value == reference.value and lag.metrics() == {"lambda": reference.value}
    assert set(lag.state_dict()) == {"value", "optimizer"}  # the keys of the checkpoints written before the hook
