"""Multi-seed experiments: every (method, env, seed) trained in its own process, then verified and evaluated.

A config (TOML or JSON, see docs/experiments.md) is validated into a frozen ``ExperimentConfig``. ``run_experiment``
lays the runs out as ``RUNS/<env>/<method>/seed<k>/``, trains up to ``jobs`` of them at once (each a
``crop-verify train`` subprocess, with ``--resume`` when the run dir holds a started run), then, per final policy, runs
the verifier and the evaluations as subprocesses of this package (``python -m crop_verify.experiment STEP``, one
per step of ``POST_STEPS``), which write ``verification.json``, ``evaluation.json`` and ``evaluation_training.json``
(the same episodes on the training env) next to the run. Finished steps are skipped on a rerun; a
failing step is logged in the run dir and does not stop the other runs. The trainer starts only in an empty dir, so
its output goes to ``seed<k>.train.log`` beside the run dir while it runs and is then appended to ``train.log``.

By concept:

- ``config``: the schema (``ExperimentConfig``, ``VerificationOptions``, ``EvaluationOptions``), its validation and
  ``load_config`` / ``config_from_dict``;
- ``plan``: the runs and their dirs (``Run``, ``plan_runs``, ``run_dir``), the trainer's arguments (``train_args``),
  when a run is complete, LPPO's derived cost limits (``derive_cost_limits``);
- ``runner``: the steps as subprocesses in their own process groups, signals, logs and timing, locally or on Ray
  (``run_experiment``, ``Outcome``, ``format_summary``, ``read_experiment``, ``read_timing``);
- ``steps``: the post-training steps run in their own processes (``verify_run``, ``evaluate_run``; ``__main__``).

The names below are the package's interface; import them from here.
"""

from crop_verify.errors import ConfigError
from crop_verify.experiment.config import (
    EvaluationOptions,
    ExperimentConfig,
    Scalar,
    VerificationOptions,
    config_from_dict,
    load_config,
    set_key,
)
from crop_verify.experiment.plan import (
    CONVERGENCE_FRACTION,
    POST_STEPS,
    Run,
    converged_cost,
    derive_cost_limits,
    env_key,
    is_complete,
    output_ok,
    plan_runs,
    run_dir,
    train_args,
)
from crop_verify.experiment.runner import (
    POST_COMMAND,
    TRAIN_COMMAND,
    Outcome,
    format_summary,
    read_experiment,
    read_timing,
    run_experiment,
)
from crop_verify.experiment.steps import evaluate_run, verify_run

__all__ = [
    "CONVERGENCE_FRACTION", "POST_COMMAND", "POST_STEPS", "TRAIN_COMMAND", "ConfigError", "EvaluationOptions",
    "ExperimentConfig", "Outcome", "Run", "Scalar", "VerificationOptions", "config_from_dict", "converged_cost",
    "derive_cost_limits", "env_key", "evaluate_run", "format_summary", "is_complete", "load_config", "output_ok",
    "plan_runs", "read_experiment", "read_timing", "run_dir", "run_experiment", "set_key", "train_args", "verify_run",
]
