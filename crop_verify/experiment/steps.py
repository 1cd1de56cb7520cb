"""The post-training steps of a run, each in its own process (``python -m crop_verify.experiment STEP RUN_DIR
EXPERIMENT_JSON``, the runner's ``POST_COMMAND``, a step of ``POST_STEPS``): the verifier's certified bounds of the
final policy, and its evaluation episodes on the evaluation env and on its training env. The verifier and the
evaluation are imported in the step's process, so the runner stays light."""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

from crop_verify.errors import ConfigError, InputError
from crop_verify.experiment.config import ExperimentConfig, set_key
from crop_verify.experiment.plan import POST_STEPS, env_key
from crop_verify.experiment.runner import read_experiment
from crop_verify.io import atomic_write_json
from crop_verify.registry import POLICY_FILE, verification_file


def verify_run(run: Path, config: ExperimentConfig) -> None:
    """Certified bounds, with the sampled estimate beside them, of the verification properties on the run's policy.

    Each set of ``verification.also`` is written first, as ``run/verification_<name>.json``, then the main set as
    ``run/verification.json`` (the results document), unless interrupted; so a ``verification.json`` means the step
    is complete. The verifier is imported here, in the step's own process, so the runner itself stays light.
    """
    for ref in config.verification.also:
        _verify_set(run, config, ref, run / verification_file(set_key(ref)))
    _verify_set(run, config, config.verification.properties, run / POST_STEPS["verify"])


def _verify_set(run: Path, config: ExperimentConfig, ref: str, out: Path) -> None:
    """``verify_run`` for one property set ``ref``, written to ``out``."""
    from crop_verify.pipeline import verify_model
    from crop_verify.properties import load_properties
    from crop_verify.results import save_results

    v = config.verification
    options = v.verify_options()
    result = verify_model(run / POLICY_FILE, load_properties(ref), ref, options, samples=v.samples, seed=v.seed)
    if result.interrupted:
        raise KeyboardInterrupt
    save_results(result.document, out)


def evaluate_run(run: Path, config: ExperimentConfig, step: str = "evaluate") -> None:
    """Evaluation episodes of the run's policy on the evaluation env (``step`` "evaluate"), or the same episodes on
    the run's training env ("evaluate_training"), written to the step's file (``POST_STEPS``)."""
    from crop_verify.evaluate import evaluate_policy

    ev = config.evaluation
    env = ev.env if step == "evaluate" else next((e for e in config.envs if env_key(e) == run.parent.parent.name), None)
    if env is None:
        raise ConfigError(f"{run}: not a run dir of this experiment (RUNS/<env>/<method>/seed<k>)")
    result = evaluate_policy(run / POLICY_FILE, env, ev.episodes, ev.seed, ev.properties)
    atomic_write_json(run / POST_STEPS[step], {**result, "properties_file": ev.properties})


def main(argv: Sequence[str]) -> int:
    """``python -m crop_verify.experiment STEP RUN_DIR EXPERIMENT_JSON``: one post-training step."""
    if len(argv) != 3 or argv[0] not in POST_STEPS:
        print(f"usage: python -m crop_verify.experiment {'|'.join(POST_STEPS)} RUN_DIR EXPERIMENT_JSON",
              file=sys.stderr)
        return 2
    from crop_verify.runtime import configure_process

    configure_process()
    step, run = argv[0], Path(argv[1])
    try:
        config, _ = read_experiment(argv[2])
        if step == "verify":
            verify_run(run, config)
        else:
            evaluate_run(run, config, step)
    except InputError as error:  # bad input: one line, as the CLI gives it
        print(f"crop_verify.experiment: error: {error}", file=sys.stderr)
        return 2
    return 0
