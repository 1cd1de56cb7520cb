"""The names every part of crop-verify agrees on, defined once and importable without torch, pymunk or numpy (the
CLI's options, config validation, results documents and the report use them; the modules named beside each
implement them).

Adding a bound rule, a branching rule, a trainer method or an environment changes this file and the module that
implements it, nothing else.
"""

from __future__ import annotations

import math
from enum import StrEnum
from pathlib import Path

BOUNDS = ("ibp", "crown", "alpha-crown")  # bound rules: crop_verify.bounds.RULES
BRANCHINGS = ("smart", "influence", "widest")  # split-dimension rules: crop_verify.branching.split_dims
DEFAULT_BOUNDS = "crown"
DEFAULT_BRANCHING = "smart"


class Status(StrEnum):
    """A certified result: ``EXACT`` when no box is left undecided (the interval is rounding-level), else
    ``BOUNDED``. A ``str``: documents store and compare the plain words."""

    EXACT = "exact"
    BOUNDED = "bounded"


class Stop(StrEnum):
    """Why a verification search ended."""

    DECIDED = "decided"  # nothing undecided is left
    EXHAUSTED = "exhausted"  # nothing left to split (near-ties, or the box cap evicted boxes)
    VIOLATION = "violation"  # a box certified violating everywhere, as asked (a witness)
    TOLERANCE = "tolerance"  # the interval is within the tolerance
    TIME = "time"  # the time limit
    INTERRUPT = "interrupt"  # Ctrl-C


SEMANTICS = ("float32", "float64")
"""What a certified bound is about: the model as onnxruntime runs it (float32 rounding of every layer bounded,
crop_verify.execution), or the extracted network in exact arithmetic (float64 margins for the verifier's own
rounding only)."""
DEFAULT_SEMANTICS = "float32"

# trainer methods: crop_verify.rl.penalties.make_penalty (what each adds to PPO)
METHODS = ("ppo", "ppo_cost", "ppo_violation", "ppo_crop", "lppo")
PENALTY_METHODS = ("ppo_cost", "ppo_violation", "ppo_crop")
"""The penalty-based baselines whose average cost at convergence sets LPPO's cost limit (the paper, Sec. IV)."""
PENALTY_COEFFICIENT = {"ppo_cost": "cost_coef", "ppo_violation": "violation_coef", "ppo_crop": "violation_coef"}
"""The TrainConfig field that scales each penalty-based method's penalty (the one a coefficient sweep varies)."""
CONSTRAINED_METHOD = "lppo"
"""The Lagrangian method: a cost critic and a multiplier instead of a penalty, and a cost limit per env."""
OURS = "ppo_crop"
"""The method the report's claims are about (CROP)."""

# environments: crop_verify.envs (registration), crop_verify.envs.layouts (the layouts)
FIXED_ENV = "crop_verify/FixedObstacles-v0"
DYNAMIC_ENV = "crop_verify/DynamicObstacles-v0"
EVALUATION_ENV = "crop_verify/Evaluation-v0"
ENV_IDS = {
    FIXED_ENV: ("fixed", 300),
    DYNAMIC_ENV: ("dynamic", 300),
    EVALUATION_ENV: ("evaluation", 400),
    "crop_verify/FixedObstacles-v1": ("fixed_v1", 250),
    "crop_verify/DynamicObstacles-v1": ("dynamic_v1", 250),
    "crop_verify/Evaluation-v1": ("evaluation_v1", 400),
}
"""Registered id -> (layout name, max_episode_steps)."""
ENVS = tuple(ENV_IDS)
"""The env ids, in registration order (experiment configs and the report's ordering)."""
CARTPOLE_COST_ENV = "crop_verify/CartPoleCost-v1"
"""CartPole-v1 with a cost (crop_verify.envs.cost): a task with a cost whose properties nobody designed."""
COST_LIMITS = {FIXED_ENV: 5.0, DYNAMIC_ENV: 12.0}
"""The paper's cost thresholds for LPPO (Sec. IV): 5 in Fixed obstacles, 12 in Dynamic obstacles."""
DEFAULT_COST_LIMIT = 5.0
"""LPPO's cost limit in an env without one in ``COST_LIMITS``."""

# the lidar of the navigation envs: crop_verify.envs.navigation; drawn by crop_verify.plots
LIDAR_RAYS = 21
LIDAR_RANGE = 3.5
"""Lidar maximum range, metres (TurtleBot3 LDS)."""
LIDAR_RAY_ANGLES = tuple((i - LIDAR_RAYS // 2) * (2.0 * math.pi / LIDAR_RAYS) for i in range(LIDAR_RAYS))
"""Ray angles from the heading, radians, counter-clockwise positive: ray ``LIDAR_RAYS // 2`` is straight ahead."""

# CROP's parameters (the paper's): crop_verify.crop.CropRule, crop_verify.rl.config.TrainConfig, crop_verify.wrappers
CROP_EPS = 0.01
CROP_BETA = 0.1
CROP_PSI = (0.0, 0.09)
CROP_PSI_INPUTS = tuple(range(LIDAR_RAYS))
"""The inputs where ``psi`` applies: the lidar rays."""
CROP_MATCHES = ("action", "contains")
"""The candidate rules: same forbidden action; same forbidden action and a box containing the state (Alg. 1 line 6)."""
CROP_MATCH = "action"
CROP_SAMPLES = 10_000
"""m, the uniform points per property box of a sampled violation."""

# the files of a run dir (crop_verify.rl.checkpoint, crop_verify.experiment) and of a runs dir (experiment)
CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.csv"
CHECKPOINT_FILE = "checkpoint.pt"
POLICY_FILE = "policy.onnx"
PROPERTIES_FILE = "properties.json"
DONE_FILE = "done"
TRAIN_LOG = "train.log"
VERIFICATION_FILE = "verification.json"
EVALUATION_FILE = "evaluation.json"
TRAINING_EVALUATION_FILE = "evaluation_training.json"  # the same episodes on the run's own training env
TIMING_FILE = "timing.json"
EXPERIMENT_FILE = "experiment.json"
SUMMARY_FILE = "summary.json"
COST_LIMITS_FILE = "cost_limits.json"

# the versioned JSON documents among them (``io.read_document``), version 1 each; properties.json and
# verification.json carry their own (crop_verify.properties, crop_verify.results)
DOCUMENT_VERSION = 1
TRAIN_CONFIG_FORMAT = "crop-verify/train-config"  # config.json
EVALUATION_FORMAT = "crop-verify/evaluation"  # evaluation.json
TIMING_FORMAT = "crop-verify/timing"  # timing.json
EXPERIMENT_FORMAT = "crop-verify/experiment"  # experiment.json
SUMMARY_FORMAT = "crop-verify/summary"  # summary.json
COST_LIMITS_FORMAT = "crop-verify/cost-limits"  # cost_limits.json


FINISHED_FILES = (POLICY_FILE, DONE_FILE)
"""What a finished training run holds (``done`` is the last file the trainer writes, ``policy.onnx`` its product):
a ``done`` marker alone does not make a run finished."""


def is_finished(run_dir: str | Path) -> bool:
    """Whether the run dir holds a finished training run (every file of ``FINISHED_FILES``)."""
    return all((Path(run_dir) / name).is_file() for name in FINISHED_FILES)


def verification_file(set_name: str = "") -> str:
    """The results document of a run: ``verification.json``, or ``verification_<set_name>.json`` for a further set."""
    return f"verification_{set_name}.json" if set_name else VERIFICATION_FILE
