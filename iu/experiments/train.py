"""The training loop: one behaviour stream, every head learned from it.

Reads top to bottom: build the scene and the agent, then per environment step act with the
behaviour head plus Ornstein-Uhlenbeck noise, store the transition with its whole reward vector,
update all heads from a replayed minibatch, and every `eval_every` steps test every head greedily,
log, and checkpoint (always at an episode boundary, so a resumed run continues exactly).
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from iu.agent import AgentConfig, ReplayBuffer, make_exploration, make_learner, make_schedule, resolve_learner
from iu.agent.behaviour import SUBSET_SCHEDULES, check_schedule_name
from iu.agent.config import check_device, check_training_steps, resolve_precision, stored_agent_config
from iu.experiments import presets
from iu.playroom.scene import OBSERVATIONS, SceneConfig
from iu.experiments.checkpoint import (
    CHECKPOINT_NAME,
    load_checkpoint,
    read_json,
    save_checkpoint,
    write_json,
)
from iu.experiments.evaluate import ComposedPolicy, Evaluator
from iu.experiments.files import CONFIG_NAME, LOCK_NAME, check_run_config, exclusive_lock
from iu.experiments.metrics import METRICS_NAME, read_metrics_file

PROGRESS_NAME = "progress.json"
PROGRESS_EVERY = 1_000  # steps between progress.json updates (read by `iu sweep`)
SATURATION_PROBE = 1_024  # replayed observations at which each evaluation row measures the actor's saturation


@dataclass
class TrainConfig:
    """Everything a run needs; written to the run folder as config.json, enough to rerun it."""

    experiment: str = presets.DEFAULT_EXPERIMENT
    """The paper's experiment to run (a preset: fig3-left, fig3-right, fig5-left, fig5-right; `iu sweep --help` describes them)."""
    tasks: int | None = None
    """Task count of the preset's stream (1 = DDPG); default the preset's largest."""
    task_list: str | None = None
    """Tasks separated by ';' that replace the preset's stream (the scene stays the preset's)."""
    intentional: str | None = None
    """Intentional task (default: the preset's, or the first of --task-list)."""
    seed: int = 0
    """Seed of the networks, the replay sampling, the noise and the scenes."""
    steps: int = 20_000
    """Environment steps to train for (a short run; --full uses the preset's full budget)."""
    out: str | None = None
    """Run folder; default runs/<experiment>-k<tasks>-s<seed>."""
    eval_every: int = 5_000
    """Environment steps between evaluations and checkpoints (a multiple of the episode length)."""
    eval_episodes: int = 10
    """Greedy test episodes per unintentional head at each evaluation."""
    eval_episodes_intentional: int = 50
    """Greedy test episodes of the intentional head at each evaluation."""
    eval_compose: int = 0
    """At each evaluation, also test every head composed from all heads: every this many steps,
    its critic picks the head whose action it values most and that head's actor acts (metrics'
    composed_test_reward; 0: not tested; a run of one head has nothing to compose and is not)."""
    schedule: str = "fixed"
    """Behaviour schedule: fixed, random-episode, switch-on-success, uniform, segment, adaptive,
    learned, composed."""
    behaviour_tasks: str | None = None
    """Tasks separated by ';' whose heads the segment, uniform and composed schedules draw from
    (default: every head); every head still learns from the stream. E.g. fig5-left's 43 tasks
    with the behaviour of its 7 pad tasks: what the extra heads add when the data stay the same."""
    save_replay: bool = True
    """Keep the replay buffer in checkpoints (needed for an exact resume; large for long runs)."""
    threads: int = 2
    """Torch CPU threads (0 leaves torch's default)."""
    scale: float | None = None
    """Arena scale override (default: the preset's)."""
    observation: str | None = None
    """The playroom's observation: "relative" (default; the paper's: each object's position
    relative to the fist) or "full" (also the fist's position in the arena and the velocities of
    the fist and every block: where the walls are, and what is moving)."""
    action_repeat: int = 1
    """Control steps (0.05 s each) that the playroom holds one action for: the agent decides every
    action_repeat x 0.05 s, each decision's rewards are read after it, and an episode is
    200 / action_repeat decisions (the same 10 s). Above 1, one decision moves the fist further
    (at most 2.5 cm per 0.05 s), so each action changes more of what its critic values; --steps,
    --eval-every and --warmup count decisions."""
    observe: str | None = None
    """The objects whose positions the playroom's observation holds, separated by commas, e.g.
    "red,blue" (default: every block, then the pad). A block left out is still in the scene and
    its tasks: a diagnostic of what the agent must attend to."""
    env: str | None = None
    """A registered Gymnasium id to train on instead of the playroom: a continuous (Box) action space, its reward vector from info["rewards"], a vector reward (MO-Gymnasium) or --rewards; --experiment, --tasks, --task-list and --scale then do not apply (docs/api.md)."""
    env_kwargs: str | None = None
    """Keyword arguments of gymnasium.make for --env, as a JSON object."""
    rewards: str | None = None
    """For --env: module:function that computes the reward vector, (obs, action, next_obs, info) -> vector, for an env that has none."""
    heads: str | None = None
    """For --env: the heads to learn, names or indices separated by commas, the intentional one among them (default: every head of the env)."""
    agent: AgentConfig = field(default_factory=AgentConfig)
    """Agent hyperparameters (default: the default agent; `agent_config("paper")` is the paper's)."""

    def validate(self, episode_steps: int) -> None:
        """ValueError naming the first bad field; `episode_steps`: the environment's time limit."""
        experiment = presets.get(self.experiment)
        if self.env is None and self.task_list is not None:
            if self.tasks != len(self.stream()):
                raise ValueError(f"--tasks {self.tasks} disagrees with the {len(self.stream())} tasks of --task-list")
        elif self.env is None and self.tasks is not None and self.tasks not in experiment.streams:
            raise ValueError(
                f"experiment {self.experiment!r} compares {experiment.task_counts} tasks, not {self.tasks}"
            )
        # The playroom's episodes all last episode_steps, so a budget ends on an episode's end
        # only at its multiples; an --env run ends at the first episode end from its budget on.
        fixed = 1 if self.env is not None else episode_steps
        check_training_steps(self.steps, fixed, self.agent)
        if self.eval_every < 1 or self.eval_every % fixed:
            raise ValueError(
                f"eval_every must be a positive multiple of the episode length ({episode_steps}), "
                f"got {self.eval_every}"
            )
        if self.eval_episodes < 1 or self.eval_episodes_intentional < 1:
            raise ValueError("eval_episodes and eval_episodes_intentional must be at least 1")
        if isinstance(self.eval_compose, bool) or not isinstance(self.eval_compose, int) or self.eval_compose < 0:
            raise ValueError(f"eval_compose must be a whole number of steps >= 0, got {self.eval_compose!r}")
        if self.threads < 0:
            raise ValueError(f"threads must be >= 0, got {self.threads}")
        if not 0 <= self.seed < 2 ** 32:
            raise ValueError(f"seed must be in [0, 2^32), got {self.seed}")

        if self.scale is not None and self.scale <= 0:
            raise ValueError(f"scale must be positive, got {self.scale}")
        if self.observation is not None and self.observation not in OBSERVATIONS:
            raise ValueError(f"observation must be one of {', '.join(OBSERVATIONS)}, got {self.observation!r}")
        check_schedule_name(self.schedule)
        if self.behaviour_tasks is not None and self.schedule not in SUBSET_SCHEDULES:
            raise ValueError(f"--behaviour-tasks goes with the {', '.join(SUBSET_SCHEDULES)} schedules, "
                             f"not {self.schedule!r}")
        check_device(self.agent.device)

    def resolved(self) -> "TrainConfig":
        """A copy with the defaults that depend on the preset filled in."""
        for name in ("intentional", "out", "task_list", "env", "rewards", "heads", "observe", "behaviour_tasks"):  # given but empty: no silent default
            if getattr(self, name) is not None and not str(getattr(self, name)).strip(" ,;"):
                raise ValueError(f"--{name.replace('_', '-')} must not be empty")
        if self.env is not None:
            for name in ("task_list", "scale", "observation", "observe"):
                if getattr(self, name) is not None:
                    raise ValueError(f"--{name.replace('_', '-')} is a playroom option; it does not apply with --env")
            if self.action_repeat != 1:
                raise ValueError("--action-repeat is a playroom option; it does not apply with --env")
            if self.agent.head_inputs != "all":  # only the playroom maps its tasks to observation columns
                raise ValueError(f"--head-inputs {self.agent.head_inputs} is a playroom option; it does not apply with --env")
        elif self.env_kwargs is not None or self.rewards is not None or self.heads is not None:
            raise ValueError("--env-kwargs, --rewards and --heads go with --env")
        experiment = presets.get(self.experiment)
        agent = self.agent
        if self.env is not None or self.task_list is not None:
            # The clipped targets' range is the env's own where the flags leave the default: an
            # --env's reward_space (MO-Gymnasium's), a task list's counts (which can exceed 1).
            first = self.intentional or (self.stream()[0] if self.env is None else None)
            env = make_env_factory(dataclasses.replace(self, tasks=None, intentional=first,
                                                       scale=self.scale or experiment.scale))()
            bounds = env.reward_bounds
            tasks = len(env.task_names)
            env.close()
            default_bounds = (AgentConfig.reward_min, AgentConfig.reward_max)
            if bounds is not None and (agent.reward_min, agent.reward_max) == default_bounds:
                agent = dataclasses.replace(agent, reward_min=bounds[0], reward_max=bounds[1])
        if self.env is not None:
            if self.tasks is not None and self.tasks != tasks:
                raise ValueError(f"--tasks {self.tasks} disagrees with the {tasks} heads of --env {self.env}")
            intentional, scale = self.intentional, None
            out = self.out or f"runs/{self.env.replace('/', '-')}-s{self.seed}"
        elif self.task_list is not None:
            tasks = self.tasks if self.tasks is not None else len(self.stream())
            intentional = self.intentional or self.stream()[0]
        else:
            tasks = self.tasks if self.tasks is not None else experiment.task_counts[-1]
            intentional = self.intentional or experiment.intentional
        if self.env is None:
            out = self.out or f"runs/{self.experiment}-k{tasks}-s{self.seed}"
            scale = self.scale if self.scale is not None else experiment.scale
        agent = dataclasses.replace(agent, precision=resolve_precision(agent.precision, tasks, agent.device),
                                    learner=resolve_learner(agent))
        return dataclasses.replace(self, tasks=tasks, out=out, scale=scale, intentional=intentional, agent=agent)

    def stream(self) -> list[str]:
        """The task strings of this run's stream, in order."""
        if self.task_list is not None:
            names = [t.strip() for t in self.task_list.split(";") if t.strip()]
            if not names:
                raise ValueError("--task-list names no task")
            from iu.tasks import parse

            canonical = [str(parse(n).expand()) for n in names]
            for i, text in enumerate(canonical):
                if text in canonical[:i]:
                    raise ValueError(f"--task-list names {names[i]!r} twice")
            return names
        return presets.get(self.experiment).tasks(self.tasks)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "TrainConfig":
        data = dict(data)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown config fields: {', '.join(sorted(unknown))}")
        agent = data.pop("agent", {})
        for target, values in ((cls, data), (AgentConfig, agent)):
            _check_field_types(target, values)
        return cls(agent=stored_agent_config(agent), **data)


def _check_field_types(cls: type, values: dict[str, Any]) -> None:
    """ValueError naming the field if a value (from a config file) is not of its field's type:
    int, float (an int will do), str or bool, each optionally None."""
    import typing

    hints = typing.get_type_hints(cls)
    for name, value in values.items():
        hint = hints.get(name)
        if hint is None:
            raise ValueError(f"unknown config field {name!r}")
        args = set(typing.get_args(hint)) or {hint}
        if value is None and type(None) in args:
            continue
        kinds = tuple(k for k in args if k in (int, float, str, bool))
        if not kinds:
            continue  # a nested config, checked by its own class
        ok = isinstance(value, kinds) and (bool in kinds or not isinstance(value, bool))
        if float in kinds and isinstance(value, int) and not isinstance(value, bool):
            ok = True
        if not ok:
            raise ValueError(f"config field {name} must be {' or '.join(k.__name__ for k in kinds)}, got {value!r}")


def decision_timing(action_repeat) -> dict[str, Any]:
    """The PlayroomEnv arguments of a playroom that holds each action `action_repeat` control
    steps (control_step, episode_steps: the same 10-s episode in fewer decisions); ValueError
    unless `action_repeat` is a whole number >= 1 that divides the episode."""
    return {"control_step": SceneConfig.control_step * action_repeat,
            "episode_steps": presets.decisions_per_episode(action_repeat)}


def behaviour_task_names(behaviour_tasks: str) -> list[str]:
    """The tasks of a --behaviour-tasks text, separated by ';'."""
    return [t.strip() for t in behaviour_tasks.split(";") if t.strip()]


def make_env_factory(config: TrainConfig, render_mode: str | None = None):
    """A function that builds one environment for this run (training and test episodes): an
    unwrapped playroom, or with `config.env` that Gymnasium env as a `VectorRewardEnv` (made
    with `render_mode`, if given, for videos)."""
    if config.env is not None:
        from iu.envs import VectorRewardEnv, load_reward_function, make_gymnasium_env, parse_env_kwargs

        kwargs = parse_env_kwargs(config.env_kwargs)
        if render_mode is not None:
            kwargs = {**kwargs, "render_mode": render_mode}
        reward_fn = load_reward_function(config.rewards) if config.rewards is not None else None
        heads = None if config.heads is None or config.heads.strip() == "all" else \
            [h.strip() for h in config.heads.split(",") if h.strip()]
        def make_vector_env() -> VectorRewardEnv:
            return VectorRewardEnv(make_gymnasium_env(config.env, kwargs), rewards=reward_fn,
                                   intentional=config.intentional, heads=heads)

        return make_vector_env

    from iu.playroom import PlayroomEnv

    experiment = presets.get(config.experiment)
    task_list = config.stream()
    timing = decision_timing(config.action_repeat)  # checked before any playroom is built, a reloaded run's too

    def make_env() -> PlayroomEnv:
        return PlayroomEnv(
            blocks=experiment.blocks,
            pad=experiment.pad,
            scale=config.scale,
            tasks=task_list,
            intentional=config.intentional,
            observation=config.observation or "relative",
            observed=None if config.observe is None else tuple(n.strip() for n in config.observe.split(",") if n.strip()),
            **timing,
        )

    return make_env


def schedule_timing(schedule: str, action_repeat: int) -> dict[str, int]:
    """The schedule's step counts (a segment's `steps`, composed's `hold`) in decisions of a
    playroom that holds each action `action_repeat` control steps, so that they last as many
    seconds as the defaults at 1 (rounded down, at least one decision each); {} at 1."""
    if action_repeat == 1:
        return {}
    import inspect

    from iu.agent.behaviour import SCHEDULES

    defaults = inspect.signature(SCHEDULES[schedule]).parameters
    return {name: max(1, defaults[name].default // action_repeat) for name in ("steps", "hold") if name in defaults}


def behaviour_heads(behaviour_tasks: str | None, task_names: list[str]) -> list[int] | None:
    """The heads that `behaviour_tasks` (tasks separated by ';') names, in its order: each
    found in the stream as `find_task` finds a task (the same one, else an equivalent one: a
    named compound by its formula), or by its name (an --env's heads); None where it is None.
    ValueError for a task the stream does not have, or one named twice."""
    if behaviour_tasks is None:
        return None
    from iu.tasks import find_task

    heads = []
    for name in behaviour_task_names(behaviour_tasks):
        try:
            head = find_task(task_names, name)
        except ValueError:  # not in the stream, or not the language's (an --env head's name)
            if name not in task_names:
                raise ValueError(f"--behaviour-tasks names {name!r}, which is not a task of this run's stream "
                                 f"({'; '.join(task_names)})") from None
            head = task_names.index(name)
        if head in heads:
            raise ValueError(f"--behaviour-tasks names {name!r} twice")
        heads.append(head)
    return heads


def head_input_masks(agent: AgentConfig, env) -> np.ndarray | None:
    """The per-head input masks that `agent.head_inputs` asks of `env` (None for "all"): its
    `task_input_masks()`, (K, obs_dim) of 0 and 1, which the playroom has."""
    if agent.head_inputs == "all":
        return None
    masks = getattr(env, "task_input_masks", None)
    if masks is None:
        raise ValueError(f"--head-inputs {agent.head_inputs} needs an environment that says which observation "
                         f"columns each task reads (a task_input_masks() method, as the playroom's); "
                         f"{type(env).__name__} has none")
    masks = masks()
    blind = [str(i) for i in np.flatnonzero(~np.asarray(masks).any(axis=1))]
    if blind:  # e.g. --observe hides every object of a head's task
        print(f"iu: with --head-inputs {agent.head_inputs}, head(s) {', '.join(blind)} read no observation "
              f"column (none of their task's objects is observed)", file=sys.stderr)
    return masks


RUN_FACTS = ("task_names", "intentional_index")  # written beside the config, derived from it


def load_run_config(run_dir: str | Path) -> TrainConfig:
    """The TrainConfig of a run folder (its config.json, less the facts derived from it)."""
    path = Path(run_dir) / CONFIG_NAME
    if not path.is_file():
        raise ValueError(f"{run_dir} is not a run folder (no {CONFIG_NAME})")
    raw = check_run_config(read_json(path), path)
    try:
        return TrainConfig.from_dict({k: v for k, v in raw.items() if k not in RUN_FACTS})
    except TypeError as exc:  # a field of the wrong kind that the dataclasses do not check
        raise ValueError(f"{path}: {exc}") from None


def _read_metrics(path: Path, up_to_step: int) -> list[dict]:
    return [row for row in read_metrics_file(path) if row["step"] <= up_to_step]


def train(config: TrainConfig, *, resume: bool = False, progress: bool = True) -> Path:
    """Train (or, with `resume`, continue) the run that `config` describes; returns its folder."""
    config = config.resolved()
    make_env = make_env_factory(config)
    env = make_env()
    config.validate(env.episode_steps)
    run_dir = Path(config.out)
    ckpt_path = run_dir / CHECKPOINT_NAME
    if run_dir.exists() and not run_dir.is_dir():
        raise ValueError(f"run folder {run_dir} is a file, not a folder")
    if not resume and run_dir.exists() and any(p.name != LOCK_NAME for p in run_dir.iterdir()):
        raise ValueError(f"run folder {run_dir} is not empty; continue it with --resume {run_dir}")
    if resume and not ckpt_path.exists() and _read_metrics(run_dir / METRICS_NAME, config.steps):
        raise ValueError(f"{run_dir} has metrics but no checkpoint to resume from")
    # One trainer per run folder: a second process (a sweep started twice) is refused at once
    # instead of interleaving its checkpoints and metrics with the first one's.
    created = not run_dir.exists()
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"cannot make the run folder {run_dir}: {exc.strerror or exc}") from None
    try:
        with exclusive_lock(run_dir / LOCK_NAME, f"run folder {run_dir}"):
            return _train_locked(config, env, make_env, resume, progress)
    except BaseException:
        # A run that failed before writing anything leaves no folder behind (bad input loses
        # nothing and adds nothing).
        if created and [p.name for p in run_dir.iterdir()] == [LOCK_NAME]:
            (run_dir / LOCK_NAME).unlink()
            run_dir.rmdir()
        raise


def _train_locked(config: TrainConfig, env, make_env, resume: bool, progress: bool) -> Path:
    """The body of `train`, with the run folder's lock held."""
    run_dir = Path(config.out)
    for stale in run_dir.glob(f".{CHECKPOINT_NAME}.*"):  # a temp file of a write that was killed
        stale.unlink()
    ckpt_path = run_dir / CHECKPOINT_NAME
    episode_steps = env.episode_steps
    if config.threads:
        torch.set_num_threads(usable_threads(config.threads))
    num_heads = len(env.task_names)
    intentional = env.intentional_index
    obs_dim = env.observation_space.shape[0]
    action_dim = env.action_space.shape[0]
    agent_cfg = config.agent

    learner = make_learner(agent_cfg, obs_dim, action_dim, num_heads, seed=config.seed,
                           input_masks=head_input_masks(agent_cfg, env), intentional=intentional)
    # Preallocated at full size; its pages are only touched as it fills.
    replay = ReplayBuffer(
        agent_cfg.replay_size, obs_dim, action_dim, num_heads, seed=config.seed, device=agent_cfg.device,
        n_step=agent_cfg.n_step, gamma=agent_cfg.gamma,
        rewarded_fraction=agent_cfg.rewarded_fraction, rare_share=agent_cfg.rare_share,
        returns=agent_cfg.self_imitation > 0,
    )
    noise = make_exploration(agent_cfg, action_dim, config.seed)
    subset = behaviour_heads(config.behaviour_tasks, list(env.task_names))
    schedule = make_schedule(config.schedule, num_heads, intentional, np.random.default_rng([config.seed, 8]),
                             **schedule_timing(config.schedule, config.action_repeat),
                             **({} if subset is None else {"heads": subset}))
    # The test episodes' physics in as many threads as the learner has (a sweep's worker: 1).
    evaluator = Evaluator(make_env, num_heads, intentional, config.eval_episodes,
                          config.eval_episodes_intentional, threads=torch.get_num_threads())

    # --- state that a checkpoint carries -----------------------------------------------------
    step, evaluations, wall_offset = 0, 0, 0.0
    env.reset(seed=config.seed)  # seeds the scene generator; episodes start at the loop's top
    if resume and ckpt_path.exists():
        ckpt = load_checkpoint(ckpt_path)
        learner.load_state_dict(ckpt["learner"])
        if ckpt.get("replay") is not None:
            replay.load_state_dict(ckpt["replay"])
        noise.load_state_dict(ckpt["noise"])
        schedule.load_state_dict(ckpt["schedule"])
        env.np_random.bit_generator.state = ckpt["env_rng"]
        step, evaluations, wall_offset = ckpt["step"], ckpt["evaluations"], ckpt["wall_s"]
        if config.steps <= step:
            raise ValueError(f"{run_dir} is already at step {step}; give --steps above it to train further")
        metrics_rows = _read_metrics(run_dir / METRICS_NAME, step)
    else:
        metrics_rows = []
    run_dir.mkdir(parents=True, exist_ok=True)
    write_json(run_dir / CONFIG_NAME, {**config.to_dict(), "task_names": env.task_names,
                                       "intentional_index": intentional})
    # Rewrite the metrics table so it holds exactly the rows up to the checkpoint.
    metrics_file = run_dir / METRICS_NAME
    metrics_file.write_text("".join(json.dumps(r) + "\n" for r in metrics_rows))

    from torch.utils.tensorboard import SummaryWriter

    # On resume, drop the events logged after the checkpoint (a crashed run's), keeping its own
    # step's evaluation, which came before the checkpoint.
    writer = SummaryWriter(str(run_dir / "tb"), purge_step=step + 1 if step else None)
    bar = _progress(progress, config.steps, step, f"{num_heads} tasks, {learner.precision}, {learner.kind}")
    last_test = metrics_rows[-1]["test_reward"][intentional] if metrics_rows else float("nan")
    episode_t = 0
    train_reward_sum, train_steps = 0.0, 0
    followed = np.zeros(num_heads)  # training steps that followed each head since the last evaluation
    losses: dict[str, float] = {}
    loss_counts: dict[str, int] = {}
    start = time.perf_counter()

    def evaluate_log_checkpoint() -> float:
        """Test every head, append a metrics row, and checkpoint at an episode boundary."""
        nonlocal evaluations, train_reward_sum, train_steps, followed, losses, loss_counts
        evaluations += 1
        test_seed = _eval_seed(config.seed, evaluations)
        result = evaluator.run(learner.act, seed=test_seed)
        composed = {}
        if config.eval_compose and num_heads > 1:  # the same test scenes, played composed (one head: as it is)
            policy = ComposedPolicy(learner, config.eval_compose)
            composed = {f"composed_{k}": v for k, v in evaluator.run(policy, seed=test_seed).as_dict().items()}
            composed["composed_choices"] = policy.counts.tolist()
        wall = wall_offset + time.perf_counter() - start
        row = {
            "step": step,
            "wall_s": round(wall, 3),
            "train_reward": train_reward_sum / train_steps if train_steps else None,
            "followed": (followed / train_steps).tolist() if train_steps else None,
            **{k: float(v) / loss_counts[k] for k, v in losses.items()},
            **replay.pool_stats(),
            "actor_saturation": learner.actor_saturation(replay.spread_observations(SATURATION_PROBE)) if len(replay)
            else None,
            **result.as_dict(),
            **composed,
        }
        metrics_rows.append(row)
        with metrics_file.open("a") as handle:
            handle.write(json.dumps(row) + "\n")
        _log_tensorboard(writer, row, env.task_names, intentional)
        train_reward_sum, train_steps, followed, losses, loss_counts = 0.0, 0, np.zeros(num_heads), {}, {}
        if episode_t == 0:  # at an episode boundary: a resume continues exactly from here
            save_checkpoint(ckpt_path, {
                "step": step,
                "evaluations": evaluations,
                "wall_s": wall,
                "learner": learner.state_dict(),
                "replay": replay.state_dict() if config.save_replay else None,
                "noise": noise.state_dict(),
                "schedule": schedule.state_dict(),
                "env_rng": env.np_random.bit_generator.state,
            })
        return row["test_reward"][intentional]

    if step == 0 and not metrics_rows:  # the initial level of every head, before any learning
        last_test = evaluate_log_checkpoint()
    # Evaluations (and checkpoints) happen at episode ends: at each multiple of eval_every for the
    # playroom, whose episodes all end there, else at the first episode end after it; the run
    # ends at the first episode end from config.steps on.
    eval_due = False
    clip_range = (agent_cfg.reward_min, agent_cfg.reward_max) if agent_cfg.target_clip else None
    while step < config.steps or episode_t:
        if episode_t == 0:
            obs, _ = env.reset()
            noise.reset()
            head = schedule.start_episode(obs, learner)
        # Act: the behaviour head's greedy action plus exploration noise (OU: temporally correlated).
        learner.observe(obs)  # the normalisation statistics, if the agent keeps them
        action = noise(learner.act(obs[None], head)[0])
        next_obs, _, terminated, truncated, info = env.step(action)
        rewards = info["rewards"]
        if clip_range is not None and not (clip_range[0] <= rewards.min() and rewards.max() <= clip_range[1]):
            bad = rewards.min() if rewards.min() < clip_range[0] else rewards.max()
            raise ValueError(f"a reward of {float(bad)!r} at step {step + 1} is outside [reward_min, reward_max] = "
                             f"{list(clip_range)}, the range the clipped TD targets assume: train again in a new "
                             f"--out (or delete {run_dir}) with this env's range as --reward-min and "
                             f"--reward-max, or with --target-clip false")
        episode_t += 1
        step += 1
        # The time limit truncates; it is not a terminal state, so the target bootstraps (and no
        # n-step return runs past it). A terminal state (an --env's own) does not bootstrap.
        episode_end = terminated or truncated or episode_t == episode_steps
        replay.add(obs, action, rewards, next_obs, terminated, last=episode_end)
        train_reward_sum += float(rewards[intentional])
        train_steps += 1
        followed[head] += 1
        head = schedule.step(rewards, None if episode_end else next_obs, learner)
        obs = next_obs
        if episode_end:
            episode_t = 0

        # Learn: every head from the same replayed minibatch (paper eq. 2-4).
        if len(replay) >= max(agent_cfg.warmup, agent_cfg.batch_size) and step % agent_cfg.update_every == 0:
            for _ in range(agent_cfg.updates_per_step):
                out = learner.update(replay.sample(agent_cfg.batch_size))
                for key, value in out.items():
                    losses[key] = losses.get(key, 0.0) + value
                    loss_counts[key] = loss_counts.get(key, 0) + 1

        eval_due = eval_due or step % config.eval_every == 0 or step >= config.steps
        if eval_due and episode_t == 0:
            last_test = evaluate_log_checkpoint()
            eval_due = False
        # (Past the budget, only once the final evaluation is in: a sweep reads a run as done then.)
        if (step % PROGRESS_EVERY == 0 and step < config.steps) or (step >= config.steps and episode_t == 0):
            write_json(run_dir / PROGRESS_NAME, {"step": step, "steps": config.steps,
                                                 "test_reward": None if last_test != last_test else last_test})
        if bar is not None:
            bar.update(1)
            if step % 200 == 0:
                bar.set_postfix_str(f"test reward {last_test:.3f} (intentional)", refresh=False)
    if bar is not None:
        bar.close()
    writer.close()
    return run_dir


def usable_threads(threads: int) -> int:
    """`threads`, or this machine's core count with a warning where `threads` exceeds it (more
    torch threads than cores only makes them wait on each other)."""
    import os
    import sys

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    if threads > cores:
        print(f"iu: --threads {threads} is more than this machine's {cores} cores; using {cores}", file=sys.stderr)
        return cores
    return threads


def _eval_seed(seed: int, evaluation: int) -> int:
    """Fresh scene seeds per evaluation, disjoint from the training stream's."""
    return int(np.random.SeedSequence([seed, 1_000_003, evaluation]).generate_state(1)[0])


def _progress(enabled: bool, total: int, initial: int, desc: str):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="step", dynamic_ncols=True, smoothing=0.05, desc=desc)


def _log_tensorboard(writer, row: dict, task_names: list[str], intentional: int) -> None:
    step = row["step"]
    writer.add_scalar("test/intentional_reward", row["test_reward"][intentional], step)
    writer.add_scalar("test/intentional_success", row["test_success"][intentional], step)
    if row["train_reward"] is not None:
        writer.add_scalar("train/intentional_reward", row["train_reward"], step)
    for key in ("critic_loss", "actor_loss"):
        if key in row:
            writer.add_scalar(f"loss/{key}", row[key], step)
    if row.get("actor_saturation") is not None:
        writer.add_scalar("train/actor_saturation", row["actor_saturation"], step)
    for name, reward, success in zip(task_names, row["test_reward"], row["test_success"]):
        writer.add_scalar(f"test_reward/{name}", reward, step)
        writer.add_scalar(f"test_success/{name}", success, step)
    for name, reward in zip(task_names, row.get("composed_test_reward") or ()):
        writer.add_scalar(f"composed_test_reward/{name}", reward, step)
    for name, share in zip(task_names, row.get("followed") or ()):
        writer.add_scalar(f"followed/{name}", share, step)
    writer.flush()
