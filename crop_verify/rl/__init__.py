"""The safe PPO family: ``ppo``, ``ppo_cost``, ``ppo_violation``, ``ppo_crop`` and ``lppo``, one trainer.

``train(config, out)`` runs one method into a run directory (see ``checkpoint``); ``TrainConfig`` holds every
hyper-parameter; ``ppo`` is the trainer, ``penalties`` what each method adds to it.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from crop_verify.envs import require_env
from crop_verify.rl.config import METHODS, ConfigError, TrainConfig

__all__ = ["METHODS", "ConfigError", "RunError", "TrainConfig", "train"]


def __getattr__(name: str) -> Any:
    """``RunError`` on first use: the checkpoint module imports torch, which ``rl.config`` users do not need."""
    if name == "RunError":
        from crop_verify.rl.checkpoint import RunError

        return RunError
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def train(config: TrainConfig, out: str | Path, resume: bool = False, progress: bool = True,
          on_update: Callable[[dict[str, Any]], None] | None = None) -> bool:
    """Train ``config`` into the run directory ``out``; return False when it already held the finished run.

    ``resume`` continues an unfinished run of the same config from its last checkpoint. ``on_update`` sees every
    metrics row after it is written (and may raise to stop the run, as a kill would).
    """
    require_env(config.env)  # before torch is imported: a typo is reported at once
    import torch

    from crop_verify.progress import Progress
    from crop_verify.rl.checkpoint import RunDir
    from crop_verify.rl.ppo import Trainer

    torch.set_num_threads(config.torch_threads)
    trainer = Trainer(config)  # checks the env and the hard-coded properties before the run directory is touched
    try:
        with RunDir(out) as run:  # locked until the run stops: a second writer is refused
            state = run.prepare(config, resume)
            if run.finished:
                return False
            if state is not None:
                run.restore(trainer, state)
            with Progress(config.num_updates, f"{config.method} {config.env.split('/')[-1]}", "update",
                          trainer.update, enabled=progress) as bar:
                while trainer.update < config.num_updates:
                    row = trainer.run_update()
                    run.append(row)
                    if trainer.update % config.checkpoint_every == 0 or trainer.update == config.num_updates:
                        run.save_checkpoint(trainer)
                    bar.set_postfix({"success": row["success_rate"], "cost": row["mean_episode_cost"]})
                    bar.update(1)
                    if on_update is not None:
                        on_update(row)
            run.finish(trainer)
    finally:
        trainer.close()
    return True
