"""The paper's experiments (SPEC section 4) as presets: a scene, an intentional task, and the
task streams compared, keyed by their task count."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class Experiment:
    """One experiment of the paper: the scene and the task streams it compares."""

    name: str
    blocks: int
    pad: bool
    scale: float
    intentional: str
    streams: dict[int, str] = field(default_factory=dict)
    """Task count -> suite kind (`"intentional"` is the one-task DDPG stream)."""
    full_steps: int = 1_000_000
    """Environment steps of a full-length run (the budget PROBES suggests)."""
    description: str = ""

    @property
    def task_counts(self) -> list[int]:
        return sorted(self.streams)

    def tasks(self, count: int) -> list[str]:
        """The canonical task strings of the stream with `count` tasks, in suite order."""
        from iu.tasks import suite

        if count not in self.streams:
            raise ValueError(
                f"experiment {self.name!r} has no stream of {count} tasks; "
                f"choose one of {self.task_counts}"
            )
        kind = self.streams[count]
        if kind == "intentional":
            return [self.intentional]
        names = [str(t) for t in suite(kind, blocks=self.blocks, pad=self.pad)]
        if len(names) != count:  # the presets and the suites must agree
            raise AssertionError(f"{self.name}: suite {kind!r} has {len(names)} tasks, not {count}")
        return names


EXPERIMENTS: dict[str, Experiment] = {
    e.name: e
    for e in [
        Experiment(
            "fig3-left", blocks=2, pad=False, scale=1.0, intentional="near(red, blue)",
            streams={1: "intentional", 6: "near-far", 18: "full"},
            description="2 blocks: bring red and blue together with 1, 6 and 18 tasks",
        ),
        Experiment(
            "fig3-right", blocks=3, pad=False, scale=1.0, intentional="near(red, blue)",
            streams={1: "intentional", 12: "near-far", 36: "full"},
            description="3 blocks: bring red and blue together with 1, 12 and 36 tasks",
        ),
        Experiment(
            "fig5-left", blocks=3, pad=True, scale=1.0, intentional="gather_to_pad",
            streams={1: "intentional", 7: "pad", 43: "full"},
            description="3 blocks and a pad: gather all blocks to the pad with 1, 7 and 43 tasks",
        ),
        Experiment(
            "fig5-right", blocks=3, pad=True, scale=1.5, intentional="gather_to_pad",
            streams={1: "intentional", 7: "pad", 43: "full"},
            description="as fig5-left on an arena with 1.5x longer sides",
        ),
    ]
}

DEFAULT_EXPERIMENT = "fig3-left"

EPISODE_STEPS = 200
"""Control steps of 0.05 s in an episode of every experiment (SceneConfig.episode_steps, SPEC's
10 s), here for what plans and reads runs without building a playroom."""


def decisions_per_episode(action_repeat) -> int:
    """An episode's decisions when each action is held `action_repeat` control steps; ValueError
    unless `action_repeat` is a whole number >= 1 that divides the episode's control steps."""
    if isinstance(action_repeat, bool) or not isinstance(action_repeat, int) \
            or action_repeat < 1 or EPISODE_STEPS % action_repeat:
        raise ValueError(f"action_repeat must be a whole number >= 1 that divides the episode's "
                         f"{EPISODE_STEPS} control steps, got {action_repeat!r}")
    return EPISODE_STEPS // action_repeat


def get(name: str) -> Experiment:
    """The experiment called `name`, or a ValueError listing the known ones."""
    try:
        return EXPERIMENTS[name]
    except KeyError:
        raise ValueError(
            f"unknown experiment {name!r}; choose one of {', '.join(EXPERIMENTS)}"
        ) from None
