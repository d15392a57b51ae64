"""The scripted pusher's level on a preset's test episodes (`iu eval --scripted`, the dashed
reference line of `iu plot`)."""

from __future__ import annotations

from dataclasses import dataclass

from iu.experiments import presets
from iu.experiments.evaluate import Evaluator

EVAL_SEED = 12345
"""The test scenes' seed of `iu eval` (agent or scripted), so that both see the same episodes."""


@dataclass(frozen=True)
class ScriptedLevel:
    """The scripted pusher's mean per-step test reward and last-step success on one task."""

    experiment: str
    task: str
    reward: float
    success: float
    episodes: int
    seed: int
    action_repeat: int = 1
    """Control steps (0.05 s) the pusher held each action for: it decided every action_repeat x 0.05 s."""


def scripted_level(experiment: str, task: str | None = None, episodes: int = 50, seed: int = EVAL_SEED,
                   scale: float | None = None, threads: int = 1, action_repeat: int = 1) -> ScriptedLevel:
    """Run the scripted pusher (`iu.playroom.scripted`) on `task` (default the preset's
    intentional task) in `episodes` test episodes of the preset's scene, seeded as
    `Evaluator.run(seed=seed)` seeds an agent's; `action_repeat`: deciding every action_repeat
    control steps, as an agent trained with `--action-repeat` does (its reward the mean over the
    episode's decisions). ValueError for a task it cannot solve."""
    from iu.experiments.train import decision_timing
    from iu.playroom import PlayroomEnv
    from iu.playroom.scripted import ScriptedPusher, scripted_act

    timing = decision_timing(action_repeat)

    preset = presets.get(experiment)
    task = preset.intentional if task is None else task
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be a positive integer, got {episodes!r}")
    scene_scale = preset.scale if scale is None else scale

    def make_env():
        return PlayroomEnv(blocks=preset.blocks, pad=preset.pad, scale=scene_scale, tasks=[task], **timing)

    ScriptedPusher(task, make_env().config)  # a task it cannot solve fails before any episode
    evaluator = Evaluator(make_env, 1, 0, 1, episodes, threads=threads)
    result = evaluator.run(scripted_act(evaluator, task), seed=seed)
    return ScriptedLevel(experiment, evaluator.task_names[0], float(result.reward[0]), float(result.success[0]),
                         episodes, seed, action_repeat)
