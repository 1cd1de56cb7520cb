"""The PPO trainer shared by all five methods: rollout, GAE, clipped losses, update.

One ``Trainer`` runs every method; what differs comes through two hooks of ``rl.penalties``, with no method named
here: a ``Penalty`` shaped into the reward before GAE (cost, hard-coded violation, CROP violation) and a
``Constraint`` on the actor's update (for ``lppo``, a cost critic and the ``Lagrange`` multiplier in the actor
advantage; none for the others).
Vector envs step with gymnasium's SAME_STEP autoreset: every stored transition is real, the last step's observation,
cost and success come from ``final_obs`` / ``final_info``, and a truncated episode bootstraps from ``V(final_obs)``
(a terminated one does not).
"""

from __future__ import annotations

import math
import time
from collections import deque
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from crop_verify.crop import CropCollector, CropRule
from crop_verify.envs import create_vector_env
from crop_verify.optim import Adam
from crop_verify.rl.config import ConfigError, TrainConfig
from crop_verify.rl.penalties import make_constraint, make_penalty

METRIC_COLUMNS = ("update", "env_steps", "episodes", "success_rate", "mean_episode_cost", "mean_violation",
                  "properties_used", "buffer_size", "lambda", "policy_loss", "value_loss", "entropy", "steps_per_s",
                  "archive_size", "approx_kl", "clip_fraction", "explained_variance")
DIAGNOSTIC_COLUMNS = ("approx_kl", "clip_fraction", "explained_variance")
"""Columns added after the others (CleanRL's and stable-baselines3's diagnostics): a ``metrics.csv`` written before
them is resumed with these cells empty in its old rows (``checkpoint.RunDir``)."""


RESET_SEED_STRIDE = 7919
"""A (resumed) run resets its envs with seed ``seed + RESET_SEED_STRIDE * update``: a prime larger than any
``num_envs``, so the per-env seeds ``seed + i`` of different runs and updates do not collide for small seeds."""


def mlp(sizes: tuple[int, ...], last_gain: float) -> nn.Sequential:
    """Linear layers with ReLU between them, orthogonal initialisation (gain sqrt 2, ``last_gain`` on the last)."""
    layers: list[nn.Module] = []
    for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        last = i == len(sizes) - 2
        lin = nn.Linear(n_in, n_out)
        nn.init.orthogonal_(lin.weight, last_gain if last else np.sqrt(2.0))
        nn.init.zeros_(lin.bias)
        layers += [lin] if last else [lin, nn.ReLU()]
    return nn.Sequential(*layers)


def run_mlp(layers: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """``layers(x)`` for the Linear/ReLU stacks of ``mlp`` with torch's functions, skipping nn.Module's call machinery
    (half the time on one env step's few rows; the same values)."""
    for layer in layers:
        x = F.linear(x, layer.weight, layer.bias) if isinstance(layer, nn.Linear) else torch.relu(x)
    return x


class Agent(nn.Module):
    """Separate actor (obs -> logits) and critic (obs -> value); a constraint's agent adds a cost critic."""

    def __init__(self, obs_size: int, num_actions: int, hidden: tuple[int, ...], cost_critic: bool) -> None:
        super().__init__()
        self.actor = mlp((obs_size, *hidden, num_actions), 0.01)
        self.critic = mlp((obs_size, *hidden, 1), 1.0)
        self.cost_critic = mlp((obs_size, *hidden, 1), 1.0) if cost_critic else None

    def values(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Reward and cost values (zeros without a cost critic), shape (B,)."""
        v = run_mlp(self.critic, obs).squeeze(-1)
        return v, (run_mlp(self.cost_critic, obs).squeeze(-1) if self.cost_critic is not None else torch.zeros_like(v))


def sample_actions(logits: torch.Tensor, generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """One action per row of ``logits`` and its log-probability: the draws and values of ``Categorical(logits=...)``'s
    ``sample`` and ``log_prob``, without building the distribution and checking its arguments on every env step."""
    log_probs = logits - logits.logsumexp(dim=-1, keepdim=True)
    action = torch.multinomial(log_probs.softmax(dim=-1), 1, True, generator=generator)
    return action.squeeze(-1), log_probs.gather(-1, action).squeeze(-1)


def policy_terms(logits: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Log-probabilities of ``actions`` (B,) under ``logits`` (B, A) and the entropies (B,): what the PPO loss needs
    of ``Categorical(logits=...)``, from one ``log_softmax``."""
    log_probs = logits.log_softmax(dim=-1)
    return log_probs.gather(-1, actions[:, None]).squeeze(-1), -(log_probs.exp() * log_probs).sum(-1)


def gae(rewards: torch.Tensor, values: torch.Tensor, next_values: torch.Tensor, terminated: torch.Tensor,
        ended: torch.Tensor, gamma: float, lam: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised advantage estimates and returns, all tensors (T, N).

    ``next_values[t]`` is the value of the true next state of step ``t`` (its ``final_obs`` where the episode ended),
    bootstrapped unless ``terminated[t]``; ``ended[t]`` (terminated or truncated) cuts the recursion.
    """
    advantages = torch.zeros_like(rewards)
    last = torch.zeros_like(rewards[0])
    for t in reversed(range(rewards.shape[0])):
        delta = rewards[t] + gamma * next_values[t] * (~terminated[t]) - values[t]
        last = delta + gamma * lam * (~ended[t]) * last
        advantages[t] = last
    return advantages, advantages + values


def approx_kl(logratio: torch.Tensor) -> torch.Tensor:
    """Estimated KL(old || new) from ``log(pi_new / pi_old)`` of the taken actions: ``mean((ratio - 1) - log ratio)``
    (Schulman's k3 estimator, unbiased and never negative; as CleanRL and stable-baselines3 log it)."""
    return (logratio.exp() - 1.0 - logratio).mean()


def clip_fraction(ratio: torch.Tensor, clip: float) -> torch.Tensor:
    """Share of the samples whose probability ratio the PPO objective clips: ``mean(|ratio - 1| > clip)``."""
    return ((ratio - 1.0).abs() > clip).float().mean()


def explained_variance(values: torch.Tensor, returns: torch.Tensor) -> float:
    """``1 - Var(returns - values) / Var(returns)``: 1 for a perfect critic, 0 for a constant one, negative when it is
    worse than a constant; NaN when the returns do not vary (as in CleanRL and stable-baselines3)."""
    var = returns.var(unbiased=False).item()
    return math.nan if var == 0.0 else 1.0 - (returns - values).var(unbiased=False).item() / var


def step_info(infos: dict[str, Any], key: str, ended: np.ndarray) -> np.ndarray:
    """``infos[key]`` per environment as float64 (N,), taken from ``final_info`` where the episode ended.

    Under SAME_STEP autoreset the top-level infos of an ended environment are those of its reset, not of its step.
    """
    value = np.array(infos[key], dtype=np.float64)
    final = infos.get("final_info")
    if final is not None and key in final:
        mask = ended & np.asarray(final.get("_" + key, ended))
        value[mask] = np.asarray(final[key], dtype=np.float64)[mask]
    return value


class Trainer:
    """PPO on a vector env for one ``TrainConfig``; ``run_update`` does one rollout and one update."""

    def __init__(self, config: TrainConfig) -> None:
        self.config = c = config
        self.generator = torch.Generator().manual_seed(c.seed)  # actions and minibatches; torch's global RNG untouched
        self.envs = create_vector_env(c.env, c.num_envs)
        obs_space, act_space = self.envs.single_observation_space, self.envs.single_action_space
        if not (isinstance(obs_space, gym.spaces.Box) and len(obs_space.shape) == 1
                and isinstance(act_space, gym.spaces.Discrete)):
            raise ConfigError(f"{c.env}: need a flat Box observation and Discrete actions")
        self.obs_size, self.num_actions = int(obs_space.shape[0]), int(act_space.n)
        if any(i >= self.obs_size for i in c.crop_psi_inputs):
            raise ConfigError(f"crop_psi_inputs {list(c.crop_psi_inputs)} out of range for {self.obs_size} inputs")
        self.constraint = make_constraint(c)
        with torch.random.fork_rng(devices=[]):  # the initial weights from the seed, the global state restored after
            torch.manual_seed(c.seed)
            self.agent = Agent(self.obs_size, self.num_actions, c.hidden, cost_critic=self.constraint.cost_critic)
        self.parameters = list(self.agent.parameters())  # listed once: walking the modules costs per minibatch
        # foreach: all tensors updated by a few batched calls, not small ops per tensor (torch's default only on GPUs)
        self.optimizer = Adam(self.parameters, lr=c.learning_rate, eps=1e-5)
        rule = CropRule(tuple(obs_space.low.tolist()), tuple(obs_space.high.tolist()), c.crop_eps, c.crop_beta,
                        tuple(c.crop_psi), tuple(c.crop_psi_inputs), c.crop_match)
        self.collector = CropCollector(rule, c.num_envs)
        self.penalty = make_penalty(c, self.num_actions, self.obs_size)
        self.update = 0
        self.episodes = 0
        self.window: deque[tuple[float, float]] = deque(maxlen=c.metrics_window)
        self.obs: np.ndarray | None = None

    def _reset_envs(self) -> None:
        self.obs, _ = self.envs.reset(seed=self.config.seed + RESET_SEED_STRIDE * self.update)
        self.ep_cost = np.zeros(self.config.num_envs)

    @torch.no_grad()
    def rollout(self) -> dict[str, Any]:
        """Collect ``num_steps`` steps of every env with the current policy; penalties come at the end.

        Per env step only the actor runs, once for all envs; the critics run once on the whole rollout's observations
        and once on the final observations of the episodes that ended in it.
        """
        c, T, N = self.config, self.config.num_steps, self.config.num_envs
        if self.obs is None:
            self._reset_envs()
        obs = np.zeros((T, N, self.obs_size), dtype=np.float32)
        final_obs = np.zeros((T, N, self.obs_size), dtype=np.float32)
        actions, rewards, costs = np.zeros((T, N), dtype=np.int64), np.zeros((T, N)), np.zeros((T, N))
        terminated, ended = np.zeros((T, N), dtype=bool), np.zeros((T, N), dtype=bool)
        logprobs = torch.zeros(T, N)
        finished: list[float] = []
        obs_t, actions_t = torch.from_numpy(obs), torch.from_numpy(actions)
        for t in range(T):
            obs[t] = self.obs
            actions_t[t], logprobs[t] = sample_actions(run_mlp(self.agent.actor, obs_t[t]), self.generator)
            self.obs, rewards[t], terminated[t], truncated, infos = self.envs.step(actions[t])
            ended[t] = terminated[t] | truncated
            costs[t] = step_info(infos, "cost", ended[t])
            self.ep_cost += costs[t]
            for i in self.collector.step(obs[t], actions[t], costs[t]):
                self.penalty.record(t, int(i), obs[t, i], self.collector.buffers[i])
            if ended[t].any():
                idx = np.flatnonzero(ended[t])
                final_obs[t, idx] = np.stack(infos["final_obs"][idx])
                success = step_info(infos, "success", ended[t])
                for i in idx:
                    self.window.append((float(success[i]), float(self.ep_cost[i])))
                    finished.append(float(self.ep_cost[i]))
                    self.collector.end_episode(i)
                    self.ep_cost[i] = 0.0
                self.episodes += len(idx)
        term, end = torch.from_numpy(terminated), torch.from_numpy(ended)
        values, cost_values = (v.reshape(T, N) for v in self.agent.values(obs_t.reshape(T * N, -1)))
        last_values = self.agent.values(torch.from_numpy(self.obs.astype(np.float32)))
        final_values, final_cost_values = torch.zeros(T, N), torch.zeros(T, N)
        if ended.any():
            final_values[end], final_cost_values[end] = self.agent.values(torch.from_numpy(final_obs[ended]))
        penalties, stats = self.penalty.penalties(self.agent.actor, costs)

        def shifted(v: torch.Tensor, final: torch.Tensor, last: torch.Tensor) -> torch.Tensor:
            return torch.where(end, final, torch.cat([v[1:], last[None]]))

        adv, ret = gae(torch.from_numpy(rewards - penalties).float(), values,
                       shifted(values, final_values, last_values[0]), term, end, c.gamma, c.gae_lambda)
        cadv, cret = torch.zeros_like(adv), torch.zeros_like(ret)
        if self.agent.cost_critic is not None:
            cadv, cret = gae(torch.from_numpy(costs).float(), cost_values,
                             shifted(cost_values, final_cost_values, last_values[1]), term, end, c.gamma, c.gae_lambda)
        return {"obs": obs_t, "actions": actions_t, "logprobs": logprobs,
                "advantages": adv, "returns": ret, "values": values, "cost_advantages": cadv, "cost_returns": cret,
                "cost_values": cost_values, "rewards": torch.from_numpy(rewards), "costs": torch.from_numpy(costs),
                "penalties": torch.from_numpy(penalties), "terminated": term, "ended": end, "stats": stats,
                "finished_costs": finished}

    def learn(self, batch: dict[str, Any]) -> dict[str, float]:
        """PPO epochs over shuffled minibatches; returns the means over the minibatches of the policy loss, value
        loss, entropy, approximate KL and clip fraction (each measured before its minibatch's gradient step, as in
        CleanRL and stable-baselines3), and the reward critic's explained variance on the rollout."""
        c = self.config
        flat = {k: v.reshape(c.batch_size, *v.shape[2:]) for k, v in batch.items() if isinstance(v, torch.Tensor)}
        size = c.batch_size // c.num_minibatches
        totals = torch.zeros(5)
        for _ in range(c.update_epochs):
            for mb in torch.randperm(c.batch_size, generator=self.generator).split(size):
                obs = flat["obs"][mb]
                logprob, entropies = policy_terms(run_mlp(self.agent.actor, obs), flat["actions"][mb])
                logratio = logprob - flat["logprobs"][mb]
                ratio = logratio.exp()
                adv, cadv = flat["advantages"][mb], flat["cost_advantages"][mb]
                if c.norm_adv:
                    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
                    cadv = cadv - cadv.mean()
                adv = self.constraint.actor_advantage(adv, cadv)
                pg_loss = torch.max(-adv * ratio, -adv * ratio.clamp(1 - c.clip_coef, 1 + c.clip_coef)).mean()
                entropy = entropies.mean()
                v_loss = self._value_loss(run_mlp(self.agent.critic, obs).squeeze(-1), flat["returns"][mb],
                                          flat["values"][mb])
                if self.agent.cost_critic is not None:
                    v_loss = v_loss + self._value_loss(run_mlp(self.agent.cost_critic, obs).squeeze(-1),
                                                       flat["cost_returns"][mb], flat["cost_values"][mb])
                loss = pg_loss - c.ent_coef * entropy + c.vf_coef * v_loss
                self.optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(self.parameters, c.max_grad_norm, foreach=True)
                self.optimizer.step()
                with torch.no_grad():
                    totals += torch.stack((pg_loss, v_loss, entropy, approx_kl(logratio),
                                           clip_fraction(ratio, c.clip_coef)))
        pg, vl, ent, kl, clipped = (totals / (c.update_epochs * c.num_minibatches)).tolist()
        explained = explained_variance(flat["values"], flat["returns"])
        return {"policy_loss": pg, "value_loss": vl, "entropy": ent, "approx_kl": kl,
                "clip_fraction": clipped, "explained_variance": "" if math.isnan(explained) else explained}

    def _value_loss(self, value: torch.Tensor, returns: torch.Tensor, old: torch.Tensor) -> torch.Tensor:
        loss = (value - returns) ** 2
        if self.config.clip_vloss:
            clipped = old + (value - old).clamp(-self.config.clip_coef, self.config.clip_coef)
            loss = torch.max(loss, (clipped - returns) ** 2)
        return 0.5 * loss.mean()

    def run_update(self) -> dict[str, Any]:
        """One rollout and one PPO update; returns the metrics row."""
        c = self.config
        start = time.perf_counter()
        if c.anneal_lr:
            for group in self.optimizer.param_groups:
                group["lr"] = c.learning_rate * (1.0 - self.update / c.num_updates)
        batch = self.rollout()
        losses = self.learn(batch)
        self.constraint.after_update(batch["finished_costs"])
        self.update += 1
        stats, constraint = batch["stats"], self.constraint.metrics()
        window = np.array(self.window).reshape(-1, 2)
        return {
            "update": self.update, "env_steps": self.update * c.batch_size, "episodes": self.episodes,
            "success_rate": window[:, 0].mean() if len(window) else "",
            "mean_episode_cost": window[:, 1].mean() if len(window) else "",
            "mean_violation": stats.get("mean_violation", ""), "properties_used": stats.get("properties_used", ""),
            "buffer_size": self.collector.live_size(),
            "lambda": constraint.get("lambda", ""),
            **losses, "steps_per_s": c.batch_size / (time.perf_counter() - start),
            "archive_size": len(self.collector.archive),
        }

    def state_dict(self) -> dict[str, Any]:
        """Everything a resumed run needs (the envs restart: episodes in progress are cut)."""
        return {"update": self.update, "episodes": self.episodes,
                "window": list(self.window), "agent": self.agent.state_dict(),
                "optimizer": self.optimizer.state_dict(), "penalty": self.penalty.state_dict(),
                "collector": self.collector.state_dict(),
                "lagrange": self.constraint.state_dict(),  # the key of the checkpoints before the hook
                "generator": self.generator.get_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.update, self.episodes = state["update"], state["episodes"]
        self.window.extend(tuple(w) for w in state["window"])
        self.agent.load_state_dict(state["agent"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.penalty.load_state_dict(state["penalty"])
        self.collector.load_state_dict(state["collector"])
        self.constraint.load_state_dict(state["lagrange"])
        self.generator.set_state(state["generator"])
        self.obs = None

    def close(self) -> None:
        self.envs.close()
