"""The trainer: GAE with truncation vs termination, SAME_STEP autoreset handling, rollout, every method end to end."""

import csv
import json
import math

import gymnasium as gym
import numpy as np
import onnxruntime as ort
import pytest
import torch

from crop_verify.properties import Property, PropertySet, load_properties, save_properties
from crop_verify.registry import METHODS
from crop_verify.rl import ConfigError, RunError, TrainConfig, train
from crop_verify.rl.checkpoint import read_checkpoint
from crop_verify.rl.ppo import (
    DIAGNOSTIC_COLUMNS,
    METRIC_COLUMNS,
    Trainer,
    approx_kl,
    clip_fraction,
    explained_variance,
    gae,
    mlp,
    run_mlp,
    sample_actions,
    step_info,
)

TINY = "crop_verify_test/Tiny-v0"
TINY_TRUNC = "crop_verify_test/TinyTrunc-v0"
FIXED = "crop_verify/FixedObstacles-v0"


class Tiny(gym.Env):
    """Stand-in navigation env: Box(23), Discrete(6), reward 1 per step, cost 1 on action 0 and on the last step.

    ``terminate`` ends the episode at step ``length`` (success); otherwise only the time limit truncates it.
    Observation input 21 counts the steps of the episode (0 after a reset).
    """

    observation_space = gym.spaces.Box(np.array([0.0] * 22 + [-1.0], np.float32), np.ones(23, np.float32))
    action_space = gym.spaces.Discrete(6)

    def __init__(self, length: int = 3, terminate: bool = True) -> None:
        self.length, self.terminate = length, terminate

    def _obs(self) -> np.ndarray:
        x = np.full(23, 0.05, np.float32)
        x[21] = self.t / 10
        return x

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {"cost": 0.0, "success": False}

    def step(self, action):
        self.t += 1
        done = self.terminate and self.t == self.length
        cost = 1.0 if (action == 0 or self.t == self.length) else 0.0
        return self._obs(), 1.0, done, False, {"cost": cost, "success": done}


for _id, _kw, _limit in ((TINY, {"terminate": True}, 50), (TINY_TRUNC, {"terminate": False}, 3)):
    if _id not in gym.registry:
        gym.register(_id, entry_point=Tiny, kwargs=_kw, max_episode_steps=_limit)


def tiny_config(**kw) -> TrainConfig:
    base = {"env": TINY, "num_envs": 2, "num_steps": 8, "num_minibatches": 2, "update_epochs": 1, "steps": 32,
            "samples": 50, "hidden": (16, 16)}
    return TrainConfig(**{**base, **kw})


def test_gae_termination_does_not_bootstrap_truncation_does():
    r = torch.tensor([[1.0], [1.0], [1.0]])
    v = torch.tensor([[0.5], [0.5], [0.5]])
    nv = torch.tensor([[0.5], [2.0], [0.5]])  # step 1 ends an episode; V(final_obs) = 2
    ended = torch.tensor([[False], [True], [False]])
    g, lam = 0.9, 0.8
    # terminated at step 1: delta_1 = 1 - 0.5; truncated: delta_1 = 1 + 0.9 * 2 - 0.5
    for terminated, d1 in ((ended, 0.5), (torch.zeros_like(ended), 2.3)):
        adv, ret = gae(r, v, nv, terminated, ended, g, lam)
        d2 = 1 + g * 0.5 - 0.5
        d0 = 1 + g * 0.5 - 0.5
        expected = [d0 + g * lam * d1, d1, d2]  # the recursion is cut after step 1
        assert adv[:, 0].tolist() == pytest.approx(expected)
        assert ret[:, 0].tolist() == pytest.approx([e + 0.5 for e in expected])


def test_diagnostics_on_a_hand_checkable_batch():
    ratio = torch.tensor([1.0, 2.0, 0.5, 1.1])
    logratio = ratio.log()
    expected_kl = (0.0 + (1.0 - math.log(2.0)) + (-0.5 + math.log(2.0)) + (0.1 - math.log(1.1))) / 4
    assert approx_kl(logratio).item() == pytest.approx(expected_kl, rel=1e-5)
    assert approx_kl(torch.zeros(3)).item() == 0.0  # an unchanged policy
    assert clip_fraction(ratio, 0.2).item() == 0.5  # 2.0 and 0.5 are clipped, 1.0 and 1.1 are not
    assert clip_fraction(ratio, 0.05).item() == 0.75
    returns = torch.tensor([1.0, 2.0, 3.0, 4.0])  # Var = 1.25
    assert explained_variance(torch.tensor([1.0, 2.0, 3.0, 5.0]), returns) == pytest.approx(1 - 0.1875 / 1.25)
    assert explained_variance(returns, returns) == 1.0
    assert explained_variance(torch.full((4,), 7.0), returns) == pytest.approx(0.0)
    assert math.isnan(explained_variance(returns, torch.ones(4)))


def test_update_reports_the_diagnostics():
    trainer = Trainer(tiny_config())
    row = trainer.run_update()
    assert set(DIAGNOSTIC_COLUMNS) <= set(row) <= set(METRIC_COLUMNS)
    assert row["approx_kl"] >= 0.0 and 0.0 <= row["clip_fraction"] <= 1.0
    assert row["explained_variance"] == "" or row["explained_variance"] <= 1.0
    trainer.close()


def test_rollout_fast_paths_give_what_torch_modules_give():
    torch.manual_seed(0)
    actor = mlp((23, 16, 16, 6), 0.5)
    x = torch.rand(4, 23)
    with torch.no_grad():
        logits = actor(x)
        assert torch.equal(run_mlp(actor, x), logits)
        torch.manual_seed(1)
        dist = torch.distributions.Categorical(logits=logits)
        expected = dist.sample()
        torch.manual_seed(1)
        action, logprob = sample_actions(logits)
    assert torch.equal(action, expected) and torch.equal(logprob, dist.log_prob(expected))


def test_step_info_takes_the_final_info_of_ended_envs():
    infos = {"cost": np.array([0.0, 0.0]), "_cost": np.array([True, True]),
             "final_info": {"cost": np.array([0.0, 1.0]), "_cost": np.array([False, True])}}
    assert step_info(infos, "cost", np.array([False, True])).tolist() == [0.0, 1.0]
    assert step_info({"cost": np.array([1.0, 0.0])}, "cost", np.array([False, False])).tolist() == [1.0, 0.0]


@pytest.mark.parametrize("env_id", [TINY, TINY_TRUNC])
def test_rollout_keeps_every_real_transition_and_the_last_step_cost(env_id):
    trainer = Trainer(tiny_config(env=env_id, num_steps=7))
    batch = trainer.rollout()
    # NEXT_STEP autoreset would put reset steps with reward 0 into the batch; SAME_STEP keeps real steps only
    assert (batch["rewards"] == 1.0).all()
    step_in_episode = torch.round(batch["obs"][:, :, 21] * 10)
    assert step_in_episode[:, 0].tolist() == [0, 1, 2, 0, 1, 2, 0]
    assert batch["ended"][:, 0].tolist() == [False, False, True, False, False, True, False]
    assert batch["terminated"].any().item() is (env_id == TINY)
    # cost 1 on the episode's last step comes from final_info, not from the reset info
    assert (batch["costs"][batch["ended"]] == 1.0).all()
    assert trainer.episodes == 4
    trainer.close()


def test_truncation_bootstraps_in_the_returns():
    trainer = Trainer(tiny_config(env=TINY_TRUNC, num_steps=3, num_envs=1, num_minibatches=1, gae_lambda=1.0))
    with torch.no_grad():
        trainer.agent.critic[-1].weight.zero_()
        trainer.agent.critic[-1].bias.fill_(5.0)
    batch = trainer.rollout()
    g = trainer.config.gamma
    assert batch["returns"][:, 0].tolist() == pytest.approx([1 + g + g * g + g ** 3 * 5, 1 + g + g * g * 5, 1 + g * 5])
    trainer.close()


@pytest.mark.slow
def test_crop_penalty_is_shaped_into_the_reward():
    trainer = Trainer(tiny_config(method="ppo_crop", violation_coef=3.0, gae_lambda=1.0))
    with torch.no_grad():  # a value of 0 everywhere, and a policy that mostly takes action 0 (cost 1 in Tiny)
        trainer.agent.critic[-1].weight.zero_()
        trainer.agent.critic[-1].bias.zero_()
        trainer.agent.actor[-1].bias[0] = 5.0
    batch = trainer.rollout()
    unsafe, penalties = batch["costs"] > 0, batch["penalties"]
    assert (penalties[~unsafe] == 0).all() and (penalties[unsafe] >= 0).all() and (penalties <= 3.0).all()
    assert (penalties > 0).any() and batch["stats"]["properties_used"] >= 1 and len(trainer.collector.archive) > 0
    # with values 0 and lambda 1, the returns are the discounted sums of reward - penalty to each episode's end
    shaped, g = (batch["rewards"] - penalties).float(), trainer.config.gamma
    expected, after = torch.zeros_like(shaped), torch.zeros_like(shaped[0])
    for t in reversed(range(shaped.shape[0])):
        after = shaped[t] + g * after * ~batch["ended"][t]
        expected[t] = after
    torch.testing.assert_close(batch["returns"], expected, rtol=1e-5, atol=1e-5)
    trainer.close()


@pytest.mark.slow
def test_every_method_runs_end_to_end(tmp_path):
    hard = PropertySet(23, 6, (Property("near", (0.0,) * 22 + (-1.0,), (0.1,) * 21 + (1.0, 1.0), (0,)),))
    save_properties(hard, tmp_path / "hard.json")
    for method in METHODS:
        out = tmp_path / method
        assert train(tiny_config(method=method, hardcoded=str(tmp_path / "hard.json"), cost_limit=0.1), out,
                     progress=False)
        with (out / "metrics.csv").open() as f:
            rows = list(csv.DictReader(f))
        assert tuple(rows[0]) == METRIC_COLUMNS and [r["update"] for r in rows] == ["1", "2"]
        assert (out / "done").exists() and (out / "checkpoint.pt").exists()
        assert json.loads((out / "config.json").read_text())["method"] == method
        props = load_properties(out / "properties.json")
        assert len(props) > 0 and all(p.source == "crop" for p in props)
        if method in ("ppo_violation", "ppo_crop"):
            assert rows[-1]["mean_violation"] != "" and float(rows[-1]["properties_used"]) > 0
        if method == "lppo":
            assert float(rows[-1]["lambda"]) > 0.001  # cost far above the limit: lambda rises
        else:
            assert rows[-1]["lambda"] == ""


def test_monitor_violation_logs_crop_violation_without_a_penalty():
    trainer = Trainer(tiny_config(method="ppo_cost", cost_coef=0.0))
    assert "mean_violation" not in trainer.rollout()["stats"]
    trainer.close()
    trainer = Trainer(tiny_config(method="lppo", monitor_violation=True))
    batch = trainer.rollout()
    assert batch["stats"]["properties_used"] >= 1 and not batch["penalties"].any()
    trainer.close()
    trainer = Trainer(tiny_config(method="ppo_cost", cost_coef=2.0, monitor_violation=True))
    batch = trainer.rollout()
    assert "mean_violation" in batch["stats"] and (batch["penalties"] == 2.0 * batch["costs"]).all()
    trainer.close()


@pytest.mark.slow
def test_export_round_trips_through_onnxruntime(tmp_path):
    assert train(tiny_config(), tmp_path / "run", progress=False)
    trainer = Trainer(tiny_config())
    trainer.load_state_dict(read_checkpoint(tmp_path / "run" / "checkpoint.pt"))
    session = ort.InferenceSession(str(tmp_path / "run" / "policy.onnx"))
    x = np.random.default_rng(0).uniform(0, 1, (17, 23)).astype(np.float32)
    (logits,) = session.run(None, {session.get_inputs()[0].name: x})
    with torch.no_grad():
        expected = trainer.agent.actor(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(logits, expected, rtol=1e-5, atol=1e-6)
    assert logits.shape == (17, 6)
    trainer.close()


@pytest.mark.slow
def test_resume_continues_without_losing_or_duplicating_rows(tmp_path):
    config = tiny_config(steps=16 * 6, checkpoint_every=2)
    full = tmp_path / "full"
    train(config, full, progress=False)

    def kill_after_3(row):
        if row["update"] == 3:
            raise KeyboardInterrupt

    cut = tmp_path / "cut"
    with pytest.raises(KeyboardInterrupt):
        train(config, cut, progress=False, on_update=kill_after_3)
    with (cut / "metrics.csv").open() as f:
        assert [r["update"] for r in csv.DictReader(f)] == ["1", "2", "3"]
    with pytest.raises(RunError, match="--resume"):
        train(config, cut, progress=False)
    assert train(config, cut, resume=True, progress=False)
    with (cut / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    with (full / "metrics.csv").open() as f:
        reference = list(csv.DictReader(f))
    assert [r["update"] for r in rows] == [str(u) for u in range(1, 7)]
    assert [r["env_steps"] for r in rows] == [r["env_steps"] for r in reference]
    same = ("episodes", "policy_loss", "value_loss", "entropy")
    assert [[r[k] for k in same] for r in rows[:2]] == [[r[k] for k in same] for r in reference[:2]]
    assert not train(config, cut, resume=True, progress=False)  # finished: not retrained


def test_metrics_csv_has_the_diagnostics_and_an_older_file_resumes(tmp_path):
    config = tiny_config(steps=16 * 4, checkpoint_every=2)

    def kill_after_3(row):
        if row["update"] == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(config, tmp_path, progress=False, on_update=kill_after_3)
    metrics = tmp_path / "metrics.csv"
    with metrics.open() as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == METRIC_COLUMNS and all(r[k] != "" for r in rows for k in ("approx_kl", "clip_fraction"))
    old = [c for c in METRIC_COLUMNS if c not in DIAGNOSTIC_COLUMNS]  # as written before the diagnostics existed
    with metrics.open("w", newline="") as f:
        writer = csv.DictWriter(f, old, extrasaction="ignore", lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)
    assert train(config, tmp_path, resume=True, progress=False)
    with metrics.open() as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == METRIC_COLUMNS and [r["update"] for r in rows] == ["1", "2", "3", "4"]
    assert [r["approx_kl"] == "" for r in rows] == [True, True, False, False]  # checkpoint at 2: rows 3, 4 are new


def test_output_dir_with_another_run_is_refused(tmp_path):
    train(tiny_config(), tmp_path / "run", progress=False)
    with pytest.raises(RunError, match="different learning_rate"):
        train(tiny_config(learning_rate=1e-3), tmp_path / "run", resume=True, progress=False)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("x")
    with pytest.raises(RunError, match="holds no training run"):
        train(tiny_config(), tmp_path / "other", progress=False)


def test_bad_config_values_and_unknown_env():
    with pytest.raises(ConfigError, match="unknown method"):
        tiny_config(method="sac")
    with pytest.raises(ConfigError, match="num_minibatches"):
        tiny_config(num_minibatches=3)
    with pytest.raises(ConfigError, match="gamma"):
        tiny_config(gamma=1.5)
    with pytest.raises(ConfigError, match="learning_rate"):
        tiny_config(learning_rate=0.0)
    with pytest.raises(ConfigError, match="unknown environment"):
        Trainer(tiny_config(env="crop_verify/Nope-v0"))
    with pytest.raises(ConfigError, match="unknown options"):
        TrainConfig.from_dict({"env": TINY, "lr": 1.0})


def test_config_round_trips_and_resolves_the_cost_limit():
    c = TrainConfig(env=FIXED, method="lppo")
    assert c.to_dict()["cost_limit"] == 5.0
    assert TrainConfig(env="crop_verify/DynamicObstacles-v0").resolved_cost_limit == 12.0
    assert TrainConfig.from_dict(c.to_dict()).to_dict() == c.to_dict()
    assert c.num_updates == -(-1_000_000 // (16 * 128))
