"""The safe PPO family: ``ppo``, ``ppo_cost``, ``ppo_violation``, ``ppo_crop`` and ``lppo``, one trainer.

``train(config, out)`` runs one method into a run directory (see ``checkpoint``); ``TrainConfig`` holds every
hyper-parameter; ``ppo`` is the trainer, ``penalties`` what each method adds to it.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from crop_verify.rl.checkpoint import RunDir, RunError
from crop_verify.rl.config import METHODS, ConfigError, TrainConfig
from crop_verify.rl.ppo import Trainer

__all__ = ["METHODS", "ConfigError", "RunError", "TrainConfig", "train"]


def train(config: TrainConfig, out: str | Path, resume: bool = False, progress: bool = True,
          on_update: Callable[[dict[str, Any]], None] | None = None) -> bool:
    """Train ``config`` into the run directory ``out``; return False when it already held the finished run.

    ``resume`` continues an unfinished run of the same config from its last checkpoint. ``on_update`` sees every
    metrics row after it is written (and may raise to stop the run, as a kill would).
    """
    torch.set_num_threads(config.torch_threads)
    trainer = Trainer(config)  # checks the env and the hard-coded properties before the run directory is touched
    try:
        run = RunDir(out)
        state = run.prepare(config, resume)
        if run.finished:
            return False
        if state is not None:
            trainer.load_state_dict(state)
        with tqdm(total=config.num_updates, initial=trainer.update, unit="update", disable=not progress,
                  desc=f"{config.method} {config.env.split('/')[-1]}") as bar:
            while trainer.update < config.num_updates:
                row = trainer.run_update()
                run.append(row)
                if trainer.update % config.checkpoint_every == 0 or trainer.update == config.num_updates:
                    run.save_checkpoint(trainer)
                bar.update(1)
                bar.set_postfix(success=row["success_rate"], cost=row["mean_episode_cost"], refresh=False)
                if on_update is not None:
                    on_update(row)
        run.finish(trainer)
    finally:
        trainer.close()
    return True
