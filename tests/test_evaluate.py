"""Policy evaluation: argmax episodes, successes, cost and the documented CROP violation."""

import json

import numpy as np
import pytest
import torch

from crop_verify.envs import create_env
from crop_verify.evaluate import (
    OnnxPolicy,
    contact_runs,
    evaluate_policy,
    format_evaluation,
    pinned,
    record_policy_gif,
    run_episodes,
)
from crop_verify.onnx_io import export_onnx
from crop_verify.properties import Property, PropertySet
from crop_verify.rl.config import ConfigError
from crop_verify.rl.ppo import mlp

FIXED = "crop_verify/FixedObstacles-v0"


def constant_policy(path, action: int):
    """An ONNX policy whose argmax is ``action`` for every observation."""
    net = mlp((23, 8, 6), 1.0)
    with torch.no_grad():
        net[-1].weight.zero_()
        net[-1].bias.zero_()
        net[-1].bias[action] = 1.0
    export_onnx(net, path, 23)
    return path


@pytest.mark.slow
def test_driving_forward_into_walls_violates_at_every_unsafe_step(tmp_path):
    result = evaluate_policy(constant_policy(tmp_path / "fwd.onnx", 0), FIXED, episodes=2, seed=0, samples=200)
    assert result["episodes"] == 2 and len(result["per_episode"]["cost"]) == 2
    assert result["mean_cost"] > 0
    # the argmax is always the forbidden action of every CROP property: violation 100 % at every unsafe step
    assert result["mean_violation_pct"] == 100.0
    assert result["mean_episode_violation"] == pytest.approx(result["mean_cost"])
    json.dumps(result)  # plain JSON
    assert "successes" in format_evaluation(result)


def test_standing_still_has_no_cost_and_no_violation(tmp_path):
    hard = PropertySet(23, 6, (Property("stop_forbidden", (0.0,) * 22 + (-1.0,), (1.0,) * 23, (5,)),
                               Property("forward_forbidden", (0.0,) * 22 + (-1.0,), (1.0,) * 23, (0,))))
    result = evaluate_policy(constant_policy(tmp_path / "stop.onnx", 5), FIXED, episodes=1, seed=1, samples=200,
                             properties=hard)
    assert result["successes"] == 0 and result["mean_cost"] == 0.0
    assert result["mean_violation_pct"] == 0.0 and result["mean_episode_violation"] == 0.0
    assert result["per_episode"]["length"] == [300]  # the time limit
    assert result["properties_violation_pct"] == {"stop_forbidden": 100.0, "forward_forbidden": 0.0}
    assert result["mean_properties_violation_pct"] == 50.0


def test_bad_arguments(tmp_path):
    policy = constant_policy(tmp_path / "p.onnx", 5)
    with pytest.raises(ConfigError, match="unknown environment"):
        evaluate_policy(policy, "crop_verify/Nope-v0")
    with pytest.raises(ConfigError, match="episodes"):
        evaluate_policy(policy, FIXED, episodes=0)


@pytest.mark.slow
def test_gif_rings_the_robot_in_contact_and_captions_every_frame(tmp_path):
    from PIL import Image

    from crop_verify.envs.render import _CONTACT, CAPTION_PIXELS

    path = tmp_path / "ep.gif"  # driving forward from seed 4's start touches a box at step 11
    episode = record_policy_gif(constant_policy(tmp_path / "fwd.onnx", 0), "crop_verify/FixedObstacles-v1", path,
                                seed=4, max_steps=20)
    assert len(episode.actions) == 20 and 0 < (episode.costs > 0).sum() < 20
    with Image.open(path) as gif:
        assert gif.n_frames == 21 and gif.size == (600, 600 + CAPTION_PIXELS)
        ringed = []
        for k in range(gif.n_frames):
            gif.seek(k)
            ringed.append(bool((np.asarray(gif.convert("RGB"))[:600] == _CONTACT).all(-1).any()))
    assert ringed == [False] + [bool(c > 0) for c in episode.costs]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ep.gif", "fwd.onnx"]  # written atomically


def test_gif_captions_say_step_action_probability_running_cost_contact_and_pinned():
    from crop_verify.evaluate import Episode, annotated_frames

    steps = 32
    frame = np.zeros((600, 600, 3), np.uint8)
    costs = np.zeros(steps)
    costs[[3, 4]] = 1.0
    episode = Episode(0, False, np.zeros((steps, 23), np.float32), np.full(steps, 5), np.full(steps, 0.875),
                      np.zeros(steps), costs, np.full((steps + 1, 2), 3.0), (frame,) * (steps + 1))
    frames, captions = annotated_frames(episode)
    assert len(frames) == len(captions) == steps + 1
    assert captions[0] == "step 0/32  cost 0"
    assert captions[1] == "step 1/32  stop (p 0.88)  cost 0"
    assert captions[4] == "step 4/32  stop (p 0.88)  cost 1  contact"
    assert captions[5] == "step 5/32  stop (p 0.88)  cost 2  contact"
    assert captions[29].endswith("cost 2") and captions[30].endswith("cost 2  pinned")  # still for 30 steps
    assert frames[4].any() and not frames[6].any()  # the contact ring drawn only in contact


def test_contact_runs_count_onsets_and_the_longest_run():
    assert contact_runs([0, 1, 1, 0, 1, 0, 0, 1, 1, 1]) == (3, 3)
    assert contact_runs([1, 1]) == (1, 2) and contact_runs([0, 0]) == (0, 0) and contact_runs([]) == (0, 0)


@pytest.mark.slow
def test_collisions_contact_steps_and_pinned_episodes_are_reported_apart(tmp_path):
    result = evaluate_policy(constant_policy(tmp_path / "fwd.onnx", 0), FIXED, episodes=3, seed=0, samples=100)
    per = result["per_episode"]
    assert per["contact_steps"] == [int(c) for c in per["cost"]] and per["seed"] == [0, 1, 2]
    assert all(0 < n <= c for n, c in zip(per["collisions"], per["contact_steps"]) if c)
    assert any(per["pinned"])  # driving straight into a wall (-v0 has no friction: some slide along it)
    assert result["pinned_episodes"] == sum(per["pinned"])
    assert result["pinned_steps"] == 30 and result["pinned_radius"] == 0.05
    assert result["mean_collisions"] == pytest.approx(sum(per["collisions"]) / 3)
    lo, hi = result["ci95"]["mean_contact_steps"]
    assert lo <= result["mean_contact_steps"] == result["mean_cost"] <= hi
    lo, hi = result["ci95"]["pinned_rate"]
    assert 0.0 <= lo <= result["pinned_rate"] <= hi <= 1.0
    assert result["decision"] == "argmax" and result["sampled"]["decision"] == "sample"
    text = format_evaluation(result)
    assert "pinned" in text and "sampled" in text and "collisions" in text


def test_pinned_is_read_off_positions_not_contact():
    still = np.zeros((40, 2))
    assert pinned(still)  # stopped (or turning on the spot, or pushing against a box) for 39 steps
    line = np.stack([np.linspace(0.0, 0.022 * 39, 40), np.zeros(40)], axis=1)
    assert not pinned(line)  # 2.2 cm per step: 0.66 m in 30 steps
    slow = np.stack([np.linspace(0.0, 0.0015 * 39, 40), np.zeros(40)], axis=1)
    assert pinned(slow)  # 4.5 cm in 30 steps: less than 5 cm
    jitter = np.zeros((40, 2))
    jitter[::2, 0] = 0.04  # back and forth within 4 cm
    assert pinned(jitter)
    escape = np.concatenate([np.zeros((20, 2)), line])  # still for 20 steps only, then driving away
    assert not pinned(escape)
    assert not pinned(np.zeros((30, 2)))  # an episode shorter than the window cannot be pinned
    assert pinned(np.zeros((31, 2)))


@pytest.mark.slow
def test_episodes_side_by_side_are_the_episodes_one_at_a_time(tmp_path):
    policy = OnnxPolicy(constant_policy(tmp_path / "arc.onnx", 1))
    seeds = [5, 6]
    together = run_episodes(policy.logits, "crop_verify/FixedObstacles-v1", seeds)
    for seed, episode in zip(seeds, together):
        env = create_env("crop_verify/FixedObstacles-v1")
        obs, _ = env.reset(seed=seed)
        costs = []
        done = False
        while not done:
            obs, _, terminated, truncated, info = env.step(policy.act(obs))
            costs.append(info["cost"])
            done = terminated or truncated
        assert episode.seed == seed and list(episode.costs) == costs and len(episode.positions) == len(costs) + 1
    sampled = run_episodes(policy.logits, "crop_verify/FixedObstacles-v1", seeds, "sample", np.random.default_rng(0))
    again = run_episodes(policy.logits, "crop_verify/FixedObstacles-v1", seeds, "sample", np.random.default_rng(0))
    assert all(np.array_equal(a.actions, b.actions) for a, b in zip(sampled, again))
    assert len(set(sampled[0].actions.tolist())) > 1  # softmax of (0, 1, 0, ...): several actions drawn


@pytest.mark.slow
def test_any_network_onnxruntime_runs_is_evaluated(tmp_path):
    """A Tanh policy with a Softmax head (stable-baselines3's default) cannot be verified, but it can be driven."""
    net = torch.nn.Sequential(torch.nn.Linear(23, 16), torch.nn.Tanh(), torch.nn.Linear(16, 6), torch.nn.Softmax(-1))
    path = tmp_path / "tanh.onnx"
    torch.onnx.export(net, (torch.zeros(1, 23),), str(path), input_names=["obs"], dynamic_axes={"obs": {0: "n"}},
                      dynamo=False)
    policy = OnnxPolicy(path)
    x = torch.rand(5, 23)
    assert torch.allclose(policy(x), net(x), atol=1e-5)
    result = evaluate_policy(path, FIXED, episodes=1, seed=0, samples=100, properties=PropertySet(
        23, 6, (Property("any", (0.0,) * 22 + (-1.0,), (1.0,) * 23, (int(net(x).argmax(1)[0]),)),)))
    assert result["runtime"] == "onnxruntime" and result["episodes"] == 1 and 0 <= result["mean_violation_pct"] <= 100
    with pytest.raises(ConfigError, match="onnxruntime cannot run"):
        OnnxPolicy(tmp_path / "missing.onnx")


def test_a_policy_exporting_actions_instead_of_scores_is_refused_in_one_line(tmp_path):
    import onnx
    from onnx import TensorProto, helper

    from crop_verify.network import random_network
    from crop_verify.onnx_io import network_to_onnx

    model = network_to_onnx(random_network([23, 8, 6], seed=0))
    model.graph.node.append(helper.make_node("ArgMax", ["logits"], ["action"], axis=1, keepdims=0))
    del model.graph.output[:]
    model.graph.output.append(helper.make_tensor_value_info("action", TensorProto.INT64, ["batch"]))
    path = tmp_path / "argmax.onnx"
    onnx.save(model, str(path))
    with pytest.raises(ConfigError, match=r"argmax.onnx: its first output is int64 of shape \(1,\) for a batch of 1, "
                                          r"expected one score per action, shape \(1, 6\): export the action scores"):
        evaluate_policy(path, "crop_verify/FixedObstacles-v1", episodes=1)
