"""What each method adds to PPO: a per-step penalty shaped into the reward, or the Lagrangian constraint.

The policy is fixed during a rollout, so the violation penalties of a whole rollout come from one batched pass at its
end (``crop_verify.estimate.violation_counts``: shared unit points scaled into every box). A box on which the
verifier's sound bounds (``bounds.decide_boxes``) already decide the policy's action (every point violates, or none
does) is counted exactly (``m`` or 0) and is not sampled; most unmerged CROP boxes are small enough for that.
A step's violation is the share of violating points over the properties it uses (a fraction in [0, 1]); its penalty
is ``violation_coef * violation``. ``ppo_cost``'s penalty is ``cost_coef * cost``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from crop_verify.bounds import decide_boxes
from crop_verify.crop import CropBuffer
from crop_verify.errors import ConfigError
from crop_verify.estimate import violation_counts
from crop_verify.network import Network
from crop_verify.properties import PropertySet, load_properties
from crop_verify.registry import CONSTRAINED_METHOD
from crop_verify.rl.config import TrainConfig

CHUNK_POINTS = 1 << 14
"""Points per forward pass: small batches keep the hidden activations in cache (about 3x faster than 1M points)."""


def bound_decisions(layers: torch.nn.Sequential, lower: torch.Tensor, upper: torch.Tensor,
                    forbidden: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Boxes (R, n) on which the argmax never (``safe``) or always (``violated``) is a forbidden action (R, A):
    the verifier's sound bounds (``bounds.decide_boxes``) on the policy's current weights."""
    safe, violated = decide_boxes(Network.from_torch(layers), lower.double().numpy(), upper.double().numpy(),
                                  forbidden.numpy())
    return torch.from_numpy(safe), torch.from_numpy(violated)


class BufferedMLP:
    """``layers(x)`` for a Linear/ReLU stack without autograd, into output buffers reused from call to call.

    The sampled violations run the policy on batches of the same size (``samples`` points) hundreds of times per
    rollout; a fresh tensor per layer and call (2.5 MB for 10,000 x 64) costs page faults, and with the ReLUs in
    place this halves the time of the pass. The same values as ``layers(x)``; the result is overwritten by the next
    call, so use it before calling again (as ``violation_counts`` does).
    """

    def __init__(self, layers: torch.nn.Sequential) -> None:
        if not isinstance(layers[0], torch.nn.Linear) or not all(
                isinstance(layer, (torch.nn.Linear, torch.nn.ReLU)) for layer in layers):
            raise TypeError("BufferedMLP takes Linear and ReLU layers, a Linear first (it runs the ReLUs in place)")
        self.layers = layers
        self.buffers: dict[tuple[int, int], torch.Tensor] = {}

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        for i, layer in enumerate(self.layers):
            if isinstance(layer, torch.nn.ReLU):
                x = x.relu_()
                continue
            out = self.buffers.get((i, len(x)))
            if out is None:
                out = self.buffers[i, len(x)] = x.new_empty(len(x), layer.out_features)
            x = torch.addmm(layer.bias, x, layer.weight.t(), out=out)
        return x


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
    """Sampled violation at unsafe steps. Subclasses say which boxes (rows) each recorded step uses.

    ``bounded`` and ``sampled`` count the boxes since construction: all of them go through the bounds, the
    undecided ones are sampled (``samples`` points each), which is where the method's time goes.
    """

    coef: float
    samples: int
    seed: int
    steps: list[tuple[int, int]] = field(default_factory=list, init=False)
    generator: torch.Generator = field(init=False)
    bounded: int = field(default=0, init=False)
    sampled: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        self.generator = torch.Generator().manual_seed(self.seed)

    def _boxes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``lower``, ``upper`` (R, n) and ``forbidden`` (R, A) of every box the rollout's steps use."""
        raise NotImplementedError

    def _rows(self) -> tuple[np.ndarray, np.ndarray]:
        """Flat ``(step, row)`` pairs: recorded step ``step`` uses box ``row``."""
        raise NotImplementedError

    def _clear(self) -> None:
        self.steps.clear()

    def penalties(self, policy: torch.nn.Sequential, costs: np.ndarray) -> tuple[np.ndarray, dict[str, float]]:
        out = np.zeros_like(costs)
        if not self.steps:
            return out, {}
        lower, upper, forbidden = self._boxes()
        step, row = self._rows()
        violation = np.zeros(len(self.steps))
        used = np.bincount(step, minlength=len(self.steps))
        if len(row):
            counts = self._counts(policy, lower, upper, forbidden)
            share = np.bincount(step, weights=counts[row] / self.samples, minlength=len(self.steps))
            violation = np.divide(share, used, out=violation, where=used > 0)
        t, env = np.array(self.steps).T
        out[t, env] = self.coef * violation
        stats = {"mean_violation": 100.0 * float(violation.mean()), "properties_used": float(used.mean())}
        self._clear()
        return out, stats

    def _counts(self, policy: torch.nn.Sequential, lower: np.ndarray, upper: np.ndarray,
                forbidden: np.ndarray) -> np.ndarray:
        """Violating points of ``samples`` per box; boxes decided by the linear bounds are not sampled."""
        dtype = next(iter(policy.parameters())).dtype
        lo, hi = torch.as_tensor(lower, dtype=dtype), torch.as_tensor(upper, dtype=dtype)
        mask = torch.as_tensor(forbidden)
        safe, violated = bound_decisions(policy, lo, hi, mask)
        counts = violated.long() * self.samples
        open_ = ~(safe | violated)
        self.bounded += len(open_)
        self.sampled += int(open_.sum())
        if open_.any():
            counts[open_] = violation_counts(BufferedMLP(policy), lo[open_], hi[open_], mask[open_], self.samples,
                                             self.generator, chunk_points=CHUNK_POINTS)
        return counts.numpy()

    def state_dict(self) -> dict[str, Any]:
        return {"generator": self.generator.get_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.generator.set_state(state["generator"])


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

    def _boxes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return (*self.properties.boxes(), self.properties.forbidden_mask())

    def _rows(self) -> tuple[np.ndarray, np.ndarray]:
        lower, upper = self.properties.boxes()
        x = np.stack(self.states)[:, None, :]
        inside = np.all((x >= lower) & (x <= upper), axis=-1)
        return np.nonzero(inside)

    def _clear(self) -> None:
        super()._clear()
        self.states.clear()


@dataclass
class CropViolation(ViolationPenalty):
    """``ppo_crop``: the properties of the environment's CROP buffer at the unsafe step (after adding or merging).

    Every box version (a property after each add or merge) that a step uses is evaluated once per rollout.
    """

    lower: list[np.ndarray] = field(default_factory=list, init=False)
    upper: list[np.ndarray] = field(default_factory=list, init=False)
    action: list[int] = field(default_factory=list, init=False)
    row_of: dict[int, int] = field(default_factory=dict, init=False)
    pairs: list[tuple[int, int]] = field(default_factory=list, init=False)
    num_actions: int

    def __post_init__(self) -> None:
        super().__post_init__()
        if not isinstance(self.num_actions, int) or self.num_actions < 1:
            raise ValueError(f"num_actions must be a positive integer, got {self.num_actions!r}")

    def record(self, t: int, env: int, state: np.ndarray, buffer: CropBuffer) -> None:
        step = len(self.steps)
        self.steps.append((t, env))
        for j, stamp in enumerate(buffer.stamp):
            row = self.row_of.get(stamp)
            if row is None:
                row = self.row_of[stamp] = len(self.action)
                self.lower.append(buffer.lower[j])
                self.upper.append(buffer.upper[j])
                self.action.append(buffer.action[j])
            self.pairs.append((step, row))

    def _boxes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        forbidden = np.zeros((len(self.action), self.num_actions), dtype=bool)
        forbidden[np.arange(len(self.action)), self.action] = True
        return np.stack(self.lower), np.stack(self.upper), forbidden

    def _rows(self) -> tuple[np.ndarray, np.ndarray]:
        step, row = np.array(self.pairs, dtype=np.int64).reshape(-1, 2).T
        return step, row

    def _clear(self) -> None:
        super()._clear()
        for items in (self.lower, self.upper, self.action, self.row_of, self.pairs):
            items.clear()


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
        CONSTRAINED_METHOD: Penalty,  # its constraint is ``Lagrange``
    }
    penalty = penalties[config.method]()
    if config.monitor_violation and not isinstance(penalty, ViolationPenalty):
        return PenaltySum((penalty, CropViolation(**{**violation, "coef": 0.0}, num_actions=num_actions)))
    return penalty


def _hardcoded(path: str, num_actions: int, input_size: int) -> PropertySet:
    props = load_properties(path)
    if (props.input_size, props.num_actions) != (input_size, num_actions):
        raise ConfigError(f"{path}: properties over {props.input_size} inputs and {props.num_actions} actions, "
                          f"the environment has {input_size} and {num_actions}")
    return props


class Lagrange:
    """LPPO's multiplier: ``lambda >= 0``, raised while the mean episode cost exceeds the limit, lowered below it.

    Once per rollout, one Adam step (OmniSafe's rule) on ``-lambda (J_c - d)``, then ``lambda`` is clamped at 0. Adam
    moves a scalar by about ``lr`` per step whatever the size of ``J_c - d``; plain gradient ascent with the same
    ``lr`` took early episode costs of about 100 into steps of about 3 and lambda to 80 within 30 updates.
    """

    def __init__(self, init: float, lr: float, limit: float) -> None:
        self.limit = limit
        self.param = torch.nn.Parameter(torch.tensor(float(init), dtype=torch.float64))
        self.optimizer = torch.optim.Adam([self.param], lr=lr)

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

    def actor_advantage(self, adv_r: torch.Tensor, adv_c: torch.Tensor) -> torch.Tensor:
        """``(A_r - lambda A_c) / (1 + lambda)``."""
        return (adv_r - self.value * adv_c) / (1.0 + self.value)

    def state_dict(self) -> dict[str, Any]:
        return {"value": self.value, "optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        with torch.no_grad():
            self.param.fill_(state["value"])
        self.optimizer.load_state_dict(state["optimizer"])
