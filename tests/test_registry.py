"""The registry: the names the parts agree on, importable without torch, and each name taken up by the module that
implements it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from crop_verify import experiment, registry
from crop_verify.crop import CropRule
from crop_verify.envs.layouts import LAYOUTS
from crop_verify.rl.config import TrainConfig
from crop_verify.rl.penalties import (
    Constraint,
    CostPenalty,
    CropViolation,
    HardcodedViolation,
    Lagrange,
    Penalty,
    make_constraint,
    make_penalty,
)

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_the_registry_imports_without_torch_or_pymunk():
    script = ("import sys, crop_verify.registry; heavy = {'torch', 'pymunk', 'matplotlib'} & set(sys.modules); "
              "assert not heavy, heavy")
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=REPO, timeout=60)
    assert out.returncode == 0, out.stderr


def test_every_env_id_is_registered_with_its_layout_and_steps():
    assert experiment.config.ENVS == registry.ENVS == tuple(registry.ENV_IDS)
    for env_id, (layout, steps) in registry.ENV_IDS.items():
        assert layout in LAYOUTS and gym.spec(env_id).max_episode_steps == steps
    assert {registry.FIXED_ENV, registry.DYNAMIC_ENV, registry.EVALUATION_ENV} <= set(registry.ENVS)
    assert set(registry.COST_LIMITS) <= set(registry.ENVS)


@pytest.mark.parametrize("method", registry.METHODS)
def test_every_method_has_its_penalty(method):
    penalty = make_penalty(TrainConfig(registry.FIXED_ENV, method), num_actions=6, input_size=23)
    kind = {"ppo": Penalty, "ppo_cost": CostPenalty, "ppo_violation": HardcodedViolation, "ppo_crop": CropViolation,
            "lppo": Penalty}[method]
    assert type(penalty) is kind
    constraint = make_constraint(TrainConfig(registry.FIXED_ENV, method))
    assert type(constraint) is (Lagrange if method == registry.CONSTRAINED_METHOD else Constraint)
    assert constraint.cost_critic == (method == registry.CONSTRAINED_METHOD)
    assert set(registry.PENALTY_METHODS) | {registry.CONSTRAINED_METHOD, registry.OURS} <= set(registry.METHODS)


def test_penalties_refuse_missing_required_arguments():
    with pytest.raises(TypeError, match="properties"):
        HardcodedViolation(coef=1.0, samples=10, seed=0)
    with pytest.raises(TypeError, match="num_actions"):
        CropViolation(coef=1.0, samples=10, seed=0)
    with pytest.raises(ValueError, match="num_actions must be a positive integer"):
        CropViolation(coef=1.0, samples=10, seed=0, num_actions=0)


def test_crop_and_lidar_defaults_are_the_registry_s():
    rule, config = CropRule((0.0,) * 23, (1.0,) * 23), TrainConfig(registry.FIXED_ENV)
    assert (rule.eps, rule.beta, rule.psi, rule.psi_inputs, rule.match) == (
        config.crop_eps, config.crop_beta, config.crop_psi, config.crop_psi_inputs, config.crop_match) == (
        registry.CROP_EPS, registry.CROP_BETA, registry.CROP_PSI, registry.CROP_PSI_INPUTS, registry.CROP_MATCH)
    angles = np.asarray(registry.LIDAR_RAY_ANGLES)
    assert len(angles) == registry.LIDAR_RAYS and angles[registry.LIDAR_RAYS // 2] == 0.0
    assert np.allclose(np.diff(angles), 2 * np.pi / registry.LIDAR_RAYS)
    env = gym.make(registry.FIXED_ENV)
    assert env.observation_space.shape == (registry.LIDAR_RAYS + 2,)
    env.close()
