"""What each method adds to PPO: a per-step penalty shaped into the reward (``Penalty``), and a constraint on the
actor's update (``Constraint``: none but ``lppo``'s ``Lagrange``). The trainer calls both through their hooks only;
``make_penalty`` and ``make_constraint`` are the one place that names a method.

The policy is fixed during a rollout, so the violation penalties of a whole rollout come from one batched pass at its
end (``crop_verify.violation``: shared unit points scaled into every box). A box on which the verifier's sound
bounds (``bounds.decide_boxes``) already decide the policy's action (every point violates, or none does) is counted
exactly (``m`` or 0) and is not sampled; most unmerged CROP boxes are small enough for that.
A step's violation is the share of violating points over the properties it uses (a fraction in [0, 1]); its penalty
is ``violation_coef * violation``. ``ppo_cost``'s penalty is ``cost_coef * cost``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from crop_verify.crop import CropBuffer
from crop_verify.errors import ConfigError
from crop_verify.optim import Adam
from crop_verify.properties import PropertySet, load_properties
from crop_verify.registry import CONSTRAINED_METHOD
from crop_verify.rl.config import TrainConfig
from crop_verify.violation import RolloutViolation, ViolationCounter


class Penalty:
    """No penalty (plain PPO, LPPO); the base of the others. ``record`` sees every unsafe step of the rollout."""

    def record(self, t: int, env: int, state: np.ndarray, buffer: CropBuffer) -> None:
        """Unsafe step ``t`` of environment ``env``, reached from ``state``; ``buffer`` is its CROP buffer after it."""

    def penalties(self, policy: torch.nn.Sequential, costs: np.ndarray) -> tuple[np.ndarray, dict[str, float]]:
        """Penalties (T, N) of the rollout just recorded, and statistics for the metrics row."""
        return np.zeros_like(costs), {}

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        pass


@dataclass
class CostPenalty(Penalty):
    """``ppo_cost``: the cost itself, times ``coef``."""

    coef: float

    def penalties(self, policy: torch.nn.Sequential, costs: np.ndarray) -> tuple[np.ndarray, dict[str, float]]:
        return self.coef * costs, {}


@dataclass
class PenaltySum(Penalty):
    """Several penalties at once (``ppo_cost`` with a violation monitor): summed, their statistics merged."""

    parts: tuple[Penalty, ...]

    def record(self, t: int, env: int, state: np.ndarray, buffer: CropBuffer) -> None:
        for part in self.parts:
            part.record(t, env, state, buffer)

    def penalties(self, policy: torch.nn.Sequential, costs: np.ndarray) -> tuple[np.ndarray, dict[str, float]]:
        total, stats = np.zeros_like(costs), {}
        for part in self.parts:
            out, part_stats = part.penalties(policy, costs)
            total += out
            stats.update(part_stats)
        return total, stats

    def state_dict(self) -> dict[str, Any]:
        return {"parts": [part.state_dict() for part in self.parts]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for part, part_state in zip(self.parts, state["parts"]):
            part.load_state_dict(part_state)


@dataclass
class ViolationPenalty(Penalty):
    """Sampled violation at unsafe steps (``violation.ViolationCounter``, whose ``bounded`` and ``sampled`` count the
    boxes). Subclasses say which boxes each recorded step uses."""

    coef: float
    samples: int
    seed: int
    steps: list[tuple[int, int]] = field(default_factory=list, init=False)
    counter: ViolationCounter = field(init=False)

    def __post_init__(self) -> None:
        self.counter = ViolationCounter(self.samples, self.seed)

    def _violations(self, policy: torch.nn.Sequential) -> tuple[np.ndarray, np.ndarray]:
        """The violation of every recorded step and the properties it uses (``ViolationCounter.per_step``)."""
        raise NotImplementedError

    def penalties(self, policy: torch.nn.Sequential, costs: np.ndarray) -> tuple[np.ndarray, dict[str, float]]:
        out = np.zeros_like(costs)
        if not self.steps:
            return out, {}
        violation, used = self._violations(policy)
        t, env = np.array(self.steps).T
        out[t, env] = self.coef * violation
        stats = {"mean_violation": 100.0 * float(violation.mean()), "properties_used": float(used.mean())}
        self.steps.clear()
        return out, stats

    def state_dict(self) -> dict[str, Any]:
        return self.counter.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.counter.load_state_dict(state)


@dataclass
class HardcodedViolation(ViolationPenalty):
    """``ppo_violation``: the hard-coded properties whose box contains the state that led to the unsafe step."""

    properties: PropertySet
    states: list[np.ndarray] = field(default_factory=list, init=False)

    def __post_init__(self) -> None:
        super().__post_init__()
        if not isinstance(self.properties, PropertySet):
            raise TypeError(f"properties must be a PropertySet, got {type(self.properties).__name__}")

    def record(self, t: int, env: int, state: np.ndarray, buffer: CropBuffer) -> None:
        self.steps.append((t, env))
        self.states.append(np.asarray(state, dtype=np.float64))

    def _violations(self, policy: torch.nn.Sequential) -> tuple[np.ndarray, np.ndarray]:
        lower, upper = self.properties.boxes()
        x = np.stack(self.states)[:, None, :]
        step, row = np.nonzero(np.all((x >= lower) & (x <= upper), axis=-1))
        self.states.clear()
        return self.counter.per_step(policy, lower, upper, self.properties.forbidden_mask(), step, row,
                                     len(self.steps))


@dataclass
class CropViolation(ViolationPenalty):
    """``ppo_crop``: the properties of the environment's CROP buffer at the unsafe step (after adding or merging),
    through ``violation.RolloutViolation``."""

    num_actions: int
    rollout: RolloutViolation = field(init=False)

    def __post_init__(self) -> None:
        super().__post_init__()
        self.rollout = RolloutViolation(self.num_actions, self.counter)

    def record(self, t: int, env: int, state: np.ndarray, buffer: CropBuffer) -> None:
        self.steps.append((t, env))
        self.rollout.record(buffer)

    def _violations(self, policy: torch.nn.Sequential) -> tuple[np.ndarray, np.ndarray]:
        return self.rollout.compute(policy)


def make_penalty(config: TrainConfig, num_actions: int, input_size: int) -> Penalty:
    """The method's penalty (``ppo_violation`` loads ``config.hardcoded``); ``monitor_violation`` adds CROP's
    violation with coefficient 0 to the methods without a violation penalty. A method of ``registry.METHODS`` gets
    its penalty here, the one place that names it."""
    violation = {"coef": config.violation_coef, "samples": config.samples, "seed": config.seed}
    penalties: dict[str, Callable[[], Penalty]] = {
        "ppo": Penalty,
        "ppo_cost": lambda: CostPenalty(config.cost_coef),
        "ppo_violation": lambda: HardcodedViolation(
            **violation, properties=_hardcoded(config.hardcoded, num_actions, input_size)),
        "ppo_crop": lambda: CropViolation(**violation, num_actions=num_actions),
        CONSTRAINED_METHOD: Penalty,  # its constraint is ``Lagrange`` (``make_constraint``)
    }
    penalty = penalties[config.method]()
    if config.monitor_violation and not isinstance(penalty, ViolationPenalty):
        return PenaltySum((penalty, CropViolation(**{**violation, "coef": 0.0}, num_actions=num_actions)))
    return penalty


def make_constraint(config: TrainConfig) -> Constraint:
    """The method's constraint on the actor's update: ``lppo``'s ``Lagrange`` multiplier (with a cost critic), none
    (``Constraint``) for the penalty methods. A constrained method of ``registry.METHODS`` gets its hook here."""
    constraints: dict[str, Callable[[], Constraint]] = {
        CONSTRAINED_METHOD: lambda: Lagrange(config.lagrange_init, config.lagrange_lr, config.resolved_cost_limit),
    }
    return constraints.get(config.method, Constraint)()


def _hardcoded(path: str, num_actions: int, input_size: int) -> PropertySet:
    props = load_properties(path)
    if (props.input_size, props.num_actions) != (input_size, num_actions):
        raise ConfigError(f"{path}: properties over {props.input_size} inputs and {props.num_actions} actions, "
                          f"the environment has {input_size} and {num_actions}")
    return props


class Constraint:
    """The trainer's constraint hook; this base is no constraint (every method but ``lppo``), changing nothing.

    ``cost_critic``: the agent gets a cost critic, whose advantages (GAE of the costs) reach ``actor_advantage``
    beside the reward's. The trainer calls ``actor_advantage`` per minibatch, ``after_update`` once per update (after
    the PPO epochs) with the costs of the episodes that ended in its rollout, and puts ``metrics`` into the metrics
    row (its keys are columns of ``ppo.METRIC_COLUMNS``; a missing one is an empty cell).
    """

    cost_critic = False

    def actor_advantage(self, adv_r: torch.Tensor, adv_c: torch.Tensor) -> torch.Tensor:
        """The advantage the policy loss uses, from the reward's ``adv_r`` and the cost's ``adv_c``."""
        return adv_r

    def after_update(self, episode_costs: Sequence[float]) -> None:
        """The costs of the episodes that ended in the update's rollout (none, possibly)."""

    def metrics(self) -> dict[str, float]:
        return {}

    def state_dict(self) -> dict[str, Any] | None:
        """None for no state (a checkpoint's ``lagrange`` entry of the methods without one)."""
        return None

    def load_state_dict(self, state: dict[str, Any] | None) -> None:
        pass


class Lagrange(Constraint):
    """LPPO's multiplier: ``lambda >= 0``, raised while the mean episode cost exceeds the limit, lowered below it.

    Once per rollout, one Adam step (OmniSafe's rule) on ``-lambda (J_c - d)``, then ``lambda`` is clamped at 0. Adam
    moves a scalar by about ``lr`` per step whatever the size of ``J_c - d``; plain gradient ascent with the same
    ``lr`` took early episode costs of about 100 into steps of about 3 and lambda to 80 within 30 updates.
    """

    cost_critic = True

    def __init__(self, init: float, lr: float, limit: float) -> None:
        self.limit = limit
        self.param = torch.nn.Parameter(torch.tensor(float(init), dtype=torch.float64))
        self.optimizer = Adam([self.param], lr=lr)

    @property
    def value(self) -> float:
        return float(self.param.detach())

    def update(self, mean_episode_cost: float) -> None:
        if not math.isfinite(mean_episode_cost):
            return
        self.optimizer.zero_grad()
        (-self.param * (mean_episode_cost - self.limit)).backward()
        self.optimizer.step()
        with torch.no_grad():
            self.param.clamp_(min=0.0)

    def after_update(self, episode_costs: Sequence[float]) -> None:
        """``update`` with the mean cost of the episodes that ended; unchanged when none did."""
        if len(episode_costs):
            self.update(float(np.mean(episode_costs)))

    def actor_advantage(self, adv_r: torch.Tensor, adv_c: torch.Tensor) -> torch.Tensor:
        """``(A_r - lambda A_c) / (1 + lambda)``."""
        return (adv_r - self.value * adv_c) / (1.0 + self.value)

    def metrics(self) -> dict[str, float]:
        return {"lambda": self.value}

    def state_dict(self) -> dict[str, Any]:
        return {"value": self.value, "optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        with torch.no_grad():
            self.param.fill_(state["value"])
        self.optimizer.load_state_dict(state["optimizer"])
