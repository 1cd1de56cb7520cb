"""CROP's violation of unsafe steps for any policy: one batched pass over the boxes the steps used.

A policy is a torch ``nn.Module`` (called on float tensors) or any callable mapping observations, a numpy array
(N, obs_dim), to action scores (N, num_actions) whose argmax is the decision. ``ViolationCounter`` counts the
violating points among ``samples`` uniform points of many boxes at once (``estimate.violation_counts``); where the
policy is a torch stack of Linear and ReLU layers, the boxes on which the verifier's sound bounds
(``bounds.decide_boxes``) already decide the action (every point violates, or none does) are counted exactly
(``samples`` or 0) without sampling, and the rest run through ``BufferedMLP``. ``RolloutViolation`` records unsafe
steps with their CROP buffer as the steps come and gives every step's violation in one pass at the end: the policy
is fixed during a rollout, so one pass serves all its steps and every box version is evaluated once. The trainer
(``rl.penalties``), the gymnasium wrappers (``wrappers``) and the stable-baselines3 callback (``sb3``) use these.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from crop_verify.bounds import decide_boxes
from crop_verify.crop import CropBuffer
from crop_verify.estimate import violation_counts
from crop_verify.network import Network

PolicyFn = torch.nn.Module | Callable[[np.ndarray], Any]
"""A torch module on float tensors, or a callable from observations (N, obs_dim) to action scores (N, A)."""

CHUNK_POINTS = 1 << 14
"""Points per forward pass: small batches keep the hidden activations in cache (about 3x faster than 1M points)."""

CALL_POINTS = 1 << 20
"""Points per call of any other policy: few, large batches (an onnxruntime session or a user's function)."""


def bound_decisions(layers: torch.nn.Sequential, lower: torch.Tensor, upper: torch.Tensor,
                    forbidden: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Boxes (R, n) on which the argmax never (``safe``) or always (``violated``) is a forbidden action (R, A):
    the verifier's sound bounds (``bounds.decide_boxes``) on the policy's current weights."""
    safe, violated = decide_boxes(Network.from_torch(layers), lower.double().numpy(), upper.double().numpy(),
                                  forbidden.numpy())
    return torch.from_numpy(safe), torch.from_numpy(violated)


def is_relu_stack(policy: Any) -> bool:
    """Whether ``policy`` is a torch ``Sequential`` of Linear and ReLU layers, a Linear first (the bounded path)."""
    return (isinstance(policy, torch.nn.Sequential) and len(policy) > 0 and isinstance(policy[0], torch.nn.Linear)
            and all(isinstance(layer, (torch.nn.Linear, torch.nn.ReLU)) for layer in policy))


class BufferedMLP:
    """``layers(x)`` for a Linear/ReLU stack without autograd, into output buffers reused from call to call.

    The sampled violations run the policy on batches of the same size (``samples`` points) hundreds of times per
    rollout; a fresh tensor per layer and call (2.5 MB for 10,000 x 64) costs page faults, and with the ReLUs in
    place this halves the time of the pass. The same values as ``layers(x)``; the result is overwritten by the next
    call, so use it before calling again (as ``violation_counts`` does).
    """

    def __init__(self, layers: torch.nn.Sequential) -> None:
        if not is_relu_stack(layers):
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


def _tensor_policy(policy: PolicyFn) -> tuple[Callable[[torch.Tensor], torch.Tensor], torch.dtype]:
    """Any policy as a function of float tensors, with the dtype its inputs are drawn in."""
    if isinstance(policy, torch.nn.Module):
        param = next(iter(policy.parameters()), None)
        return policy, (param.dtype if param is not None else torch.float32)

    def call(x: torch.Tensor) -> torch.Tensor:
        y = policy(x.numpy())
        return y if isinstance(y, torch.Tensor) else torch.from_numpy(np.asarray(y))

    return call, torch.float32


@dataclass
class ViolationCounter:
    """Violating points among ``samples`` uniform points of each of many boxes, for one policy per call, seeded.

    ``bounded`` and ``sampled`` count the boxes since construction: every box of a Linear/ReLU policy goes through
    the bounds, the undecided ones (and every box of any other policy) are sampled, which is where the time goes.
    """

    samples: int
    seed: int
    generator: torch.Generator = field(init=False)
    bounded: int = field(default=0, init=False)
    sampled: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        if not isinstance(self.samples, int) or self.samples < 1:
            raise ValueError(f"samples must be a positive integer, got {self.samples!r}")
        self.generator = torch.Generator().manual_seed(self.seed)

    def counts(self, policy: PolicyFn, lower: np.ndarray, upper: np.ndarray, forbidden: np.ndarray) -> np.ndarray:
        """Violating points (R,) in the boxes ``lower``, ``upper`` (R, n) whose forbidden actions are ``forbidden``
        (bool (R, A))."""
        mask = torch.as_tensor(forbidden)
        if not is_relu_stack(policy):
            fn, dtype = _tensor_policy(policy)
            self.sampled += len(lower)
            lo, hi = torch.as_tensor(lower, dtype=dtype), torch.as_tensor(upper, dtype=dtype)
            return violation_counts(fn, lo, hi, mask, self.samples, self.generator, chunk_points=CALL_POINTS).numpy()
        dtype = next(iter(policy.parameters())).dtype
        lo, hi = torch.as_tensor(lower, dtype=dtype), torch.as_tensor(upper, dtype=dtype)
        safe, violated = bound_decisions(policy, lo, hi, mask)
        counts = violated.long() * self.samples
        open_ = ~(safe | violated)
        self.bounded += len(open_)
        self.sampled += int(open_.sum())
        if open_.any():
            counts[open_] = violation_counts(BufferedMLP(policy), lo[open_], hi[open_], mask[open_], self.samples,
                                             self.generator, chunk_points=CHUNK_POINTS)
        return counts.numpy()

    def per_step(self, policy: PolicyFn, lower: np.ndarray, upper: np.ndarray, forbidden: np.ndarray,
                 step: np.ndarray, row: np.ndarray, num_steps: int) -> tuple[np.ndarray, np.ndarray]:
        """The violation (a fraction in [0, 1], float (S,)) of ``num_steps`` steps, where step ``step[k]`` uses box
        ``row[k]``: its violating points over its boxes' points; and how many boxes each step uses (int (S,)).
        A step that uses no box has violation 0; no box is evaluated when no step uses one."""
        violation = np.zeros(num_steps)
        used = np.bincount(step, minlength=num_steps)
        if len(row):
            counts = self.counts(policy, lower, upper, forbidden)
            share = np.bincount(step, weights=counts[row] / self.samples, minlength=num_steps)
            violation = np.divide(share, used, out=violation, where=used > 0)
        return violation, used

    def state_dict(self) -> dict[str, Any]:
        return {"generator": self.generator.get_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.generator.set_state(state["generator"])


@dataclass
class RolloutViolation:
    """CROP's violation of unsafe steps: each step on the properties of its environment's CROP buffer at that step
    (after the step's property was added or merged), recorded as the steps come and computed for one policy at once.

    Every box version (a property after each add or merge, named by its stamp) that a recorded step uses is
    evaluated once per ``compute``.
    """

    num_actions: int
    counter: ViolationCounter
    lower: list[np.ndarray] = field(default_factory=list, init=False)
    upper: list[np.ndarray] = field(default_factory=list, init=False)
    action: list[int] = field(default_factory=list, init=False)
    row_of: dict[int, int] = field(default_factory=dict, init=False)
    pairs: list[tuple[int, int]] = field(default_factory=list, init=False)
    steps: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        if not isinstance(self.num_actions, int) or self.num_actions < 1:
            raise ValueError(f"num_actions must be a positive integer, got {self.num_actions!r}")

    def __len__(self) -> int:
        """Steps recorded since the last ``compute``."""
        return self.steps

    def record(self, buffer: CropBuffer) -> None:
        """An unsafe step whose environment's buffer, after the step, is ``buffer``."""
        for j, stamp in enumerate(buffer.stamp):
            row = self.row_of.get(stamp)
            if row is None:
                row = self.row_of[stamp] = len(self.action)
                self.lower.append(buffer.lower[j])
                self.upper.append(buffer.upper[j])
                self.action.append(buffer.action[j])
            self.pairs.append((self.steps, row))
        self.steps += 1

    def compute(self, policy: PolicyFn) -> tuple[np.ndarray, np.ndarray]:
        """The violation of every step recorded since the last call, in order (``ViolationCounter.per_step``), and
        the properties each used; the record is cleared."""
        if not self.steps:
            return np.zeros(0), np.zeros(0, dtype=np.int64)
        forbidden = np.zeros((len(self.action), self.num_actions), dtype=bool)
        forbidden[np.arange(len(self.action)), self.action] = True
        step, row = np.array(self.pairs, dtype=np.int64).reshape(-1, 2).T
        out = self.counter.per_step(policy, np.stack(self.lower), np.stack(self.upper), forbidden, step, row,
                                    self.steps)
        self.clear()
        return out

    def clear(self) -> None:
        """Forget the recorded steps."""
        for items in (self.lower, self.upper, self.action, self.row_of, self.pairs):
            items.clear()
        self.steps = 0
