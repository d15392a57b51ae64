"""A finished or running run folder, loaded back: its config, its agent, its metrics."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from iu.experiments.checkpoint import CHECKPOINT_NAME, load_checkpoint, read_json
from iu.experiments.files import check_run_config
from iu.experiments.train import (CONFIG_NAME, METRICS_NAME, TrainConfig, head_input_masks, load_run_config,
                                  make_env_factory, read_metrics_file)


@dataclass
class LoadedRun:
    """A run folder's config, its environment factory, and its learner at the last checkpoint."""

    path: Path
    config: TrainConfig
    task_names: list[str]
    intentional_index: int
    learner: object
    step: int
    make_env: object

    def head_index(self, task: str) -> int:
        """The head whose task is `task` (any spelling that parses to the same task); for an --env
        run, the head of that name or index."""
        if self.config.env is not None:
            from iu.envs.vector import head_index

            return head_index(task, self.task_names, "this run")
        from iu.tasks import find_task

        return find_task(self.task_names, task)


def load_run(path: str | Path) -> LoadedRun:
    """Load a run folder written by `iu train`; a clear error if it is not one."""
    from iu.agent import make_learner
    from iu.agent.config import device_problem

    path = Path(path)
    config = load_run_config(path)
    raw = check_run_config(read_json(path / CONFIG_NAME), path / CONFIG_NAME)
    task_names, intentional = raw["task_names"], raw["intentional_index"]
    ckpt = load_checkpoint(path / CHECKPOINT_NAME)
    make_env = make_env_factory(config)
    env = make_env()
    agent = config.agent
    if device_problem(agent.device):  # trained on a GPU, looked at on a machine without one
        agent = dataclasses.replace(agent, device="cpu")
    learner = make_learner(
        agent, env.observation_space.shape[0], env.action_space.shape[0], len(task_names),
        seed=config.seed, input_masks=head_input_masks(agent, env), intentional=intentional,
    )
    learner.load_state_dict(ckpt["learner"])
    return LoadedRun(path, config, task_names, intentional, learner, ckpt["step"], make_env)


def read_metrics(path: str | Path) -> list[dict]:
    """The rows of a run's metrics.jsonl (one per evaluation)."""
    file = Path(path) / METRICS_NAME
    if not file.is_file():
        raise ValueError(f"{path} has no {METRICS_NAME}")
    return read_metrics_file(file)


def metrics_arrays(rows: list[dict]) -> dict[str, np.ndarray]:
    """Steps (E,), test reward and success (E, K) of a run's metrics rows."""
    return {
        "step": np.array([r["step"] for r in rows]),
        "test_reward": np.array([r["test_reward"] for r in rows], dtype=float),
        "test_success": np.array([r["test_success"] for r in rows], dtype=float),
    }
