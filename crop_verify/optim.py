"""Adam, written out: ``torch.optim.Adam`` imports torch's compiler (``torch._dynamo``) on its first step, 2-7 s
here, a cost every training and verifier process would pay for a dozen lines of arithmetic.

The same update as ``torch.optim.Adam`` without weight decay or amsgrad on CPU, operation for operation (the
trainer's runs are bit for bit those of ``torch.optim.Adam``; tests/test_optim.py), and the same state-dict
layout, so checkpoints written with either load into the other.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor


class Adam:
    """Adam over ``params``; ``param_groups[0]["lr"]`` is the learning rate (a schedule sets it, as with torch's)."""

    def __init__(self, params: Sequence[Tensor], lr: float, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8) -> None:
        self.params = list(params)
        self.param_groups = [{"lr": lr, "betas": betas, "eps": eps, "weight_decay": 0, "amsgrad": False,
                              "params": list(range(len(self.params)))}]
        self.steps = 0
        self.exp_avg = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params]
        self.exp_avg_sq = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params]

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self, grads: Sequence[Tensor | None] | None = None) -> None:
        """One update from ``grads`` (default: each parameter's ``.grad``; a parameter without one is left)."""
        grads = [p.grad for p in self.params] if grads is None else grads
        group = self.param_groups[0]
        lr, (beta1, beta2), eps = group["lr"], group["betas"], group["eps"]
        self.steps += 1
        step_size = lr / (1 - beta1 ** self.steps)
        correction2_sqrt = (1 - beta2 ** self.steps) ** 0.5
        for p, g, m, v in zip(self.params, grads, self.exp_avg, self.exp_avg_sq):
            if g is None:
                continue
            m.lerp_(g, 1 - beta1)
            v.mul_(beta2).addcmul_(g, g, value=1 - beta2)
            p.addcdiv_(m, (v.sqrt() / correction2_sqrt).add_(eps), value=-step_size)

    def state_dict(self) -> dict[str, Any]:
        """torch's layout: ``state`` per parameter index (``step`` a float32 tensor) and ``param_groups``."""
        state = {} if self.steps == 0 else {
            i: {"step": torch.tensor(float(self.steps)), "exp_avg": m.clone(), "exp_avg_sq": v.clone()}
            for i, (m, v) in enumerate(zip(self.exp_avg, self.exp_avg_sq))}
        return {"state": state, "param_groups": [dict(self.param_groups[0])]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """A state from ``state_dict`` here or from ``torch.optim.Adam`` over parameters of the same shapes."""
        entries = state["state"]
        group = state["param_groups"][0]
        if len(group["params"]) != len(self.params):
            raise ValueError(f"the optimizer state has {len(group['params'])} parameters, this one {len(self.params)}")
        self.param_groups[0].update(lr=group["lr"], betas=tuple(group["betas"]), eps=group["eps"])
        steps = {int(float(e["step"])) for e in entries.values()}
        if len(steps) > 1:
            raise ValueError(f"the optimizer state's parameters are at different steps {sorted(steps)}")
        self.steps = steps.pop() if steps else 0
        for i, key in enumerate(group["params"]):
            if key in entries:
                self.exp_avg[i].copy_(entries[key]["exp_avg"])
                self.exp_avg_sq[i].copy_(entries[key]["exp_avg_sq"])
