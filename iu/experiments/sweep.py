"""Sweeps: every task count x schedule x seed of one experiment, run in parallel and resumable.

`plan(config)` turns a `SweepConfig` into one `TrainConfig` per run; `run_sweep(config)` runs
them. A sweep folder holds one run folder per run and a manifest:

    <out>/sweep.json                 the SweepConfig and the run folders (relative names) of the
                                     latest call, and the same of every earlier call
                                     (`earlier_calls`, oldest first)
    <out>/k<K>-<schedule>-s<seed>/   a run folder written by `iu train` (config.json,
                                     metrics.jsonl, progress.json, checkpoint.pt, tb/)
    <out>/errors/<run>.txt           the traceback of a run that failed (removed when it succeeds)

The schedule is always part of a run folder's name (`k18-fixed-s0`), so that adding schedules to
a sweep later never renames the runs already there.

Calling `run_sweep` again with the same arguments is how an interrupted sweep is continued:
finished runs (progress.json or metrics.jsonl at the planned step count) are skipped, runs with
a checkpoint continue from it (`train(..., resume=True)`), and the rest start. Raising `steps`
extends every run from its last checkpoint. A run folder trained with a different configuration
(other than `steps`) is an error, not silently mixed in.

Runs go either to local worker processes (multiprocessing, spawn context; `workers=1` runs them
one after another in this process) or, with `ray`, to Ray tasks of one CPU each. A Ray task
returns the run's small files (config.json, metrics.jsonl, progress.json) and the driver writes
them into its own sweep folder, so a cluster whose nodes do not share a disk still leaves the
metrics (and so the plots) on the driver; checkpoints, tb/ and the replay stay on the disk of
the node that ran the run, so resuming an unfinished run there needs a shared disk (or the same
node). Run folders are passed to Ray tasks as absolute paths of the driver.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import sys
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

from iu.experiments import presets
from iu.experiments.files import CONFIG_NAME, LOCK_NAME, exclusive_lock

if TYPE_CHECKING:  # imported lazily: `iu --help` should not pay for torch
    from iu.agent import AgentConfig
    from iu.experiments.train import TrainConfig

MANIFEST_NAME = "sweep.json"
ERRORS_DIR = "errors"
SCHEDULES = ("fixed", "random-episode", "switch-on-success", "uniform", "segment", "adaptive", "learned",
             "composed")
"""Behaviour schedules (design.md); validation asks `iu.agent.SCHEDULES` when it imports."""
POLL_S = 1.0  # seconds between progress polls


class SweepFailed(RuntimeError):
    """Raised by `run_sweep` after every run has ended when some of them failed.

    `failures` maps each failed run's folder to its error (the last line of its traceback)."""

    def __init__(self, sweep_dir: Path, failures: dict[Path, str]):
        self.sweep_dir = sweep_dir
        self.failures = failures
        lines = [f"{len(failures)} run(s) of the sweep in {sweep_dir} failed:"]
        lines += [f"  {path}: {error}" for path, error in failures.items()]
        super().__init__("\n".join(lines))


@dataclass
class SweepConfig:
    """One experiment's runs: every task count x schedule x seed, with one training budget."""

    experiment: str = presets.DEFAULT_EXPERIMENT
    """The paper's experiment to run (a preset: fig3-left, fig3-right, fig5-left, fig5-right; `iu sweep --help` describes them)."""
    seeds: int = 3
    """Number of seeds per task count and schedule: seeds 0 .. seeds-1."""
    tasks: list[int] | None = None
    """Task counts to compare (each one of the preset's streams); default all of the preset's."""
    schedules: list[str] = field(default_factory=lambda: ["fixed"])
    """Behaviour schedules to compare: fixed, random-episode, switch-on-success, uniform, segment, adaptive,
    learned, composed."""
    steps: int = 20_000
    """Environment steps of every run (the preset's full budget is `presets.get(name).full_steps`)."""
    eval_every: int = 5_000
    """Environment steps between evaluations and checkpoints (a multiple of the episode length)."""
    eval_episodes: int = 10
    """Greedy test episodes per unintentional head at each evaluation."""
    eval_episodes_intentional: int = 50
    """Greedy test episodes of the intentional head at each evaluation."""
    eval_compose: int = 0
    """At each evaluation, also test every head composed from all heads by its critic, a choice
    every this many steps (`TrainConfig.eval_compose`; 0: not tested). How runs are tested, not
    what they learn: the sweep's value replaces a run's own when the sweep continues it."""
    behaviour_tasks: str | None = None
    """Tasks separated by ';' whose heads the segment, uniform and composed schedules draw from
    (as `iu train --behaviour-tasks`); each run follows those of them that its stream holds, so
    that one list serves every task count (fig5-left's 7 pad tasks: the 1-task run follows
    gather_to_pad, the 7- and 43-task runs all 7). Default: every head."""
    action_repeat: int = 1
    """Control steps (0.05 s each) that the playroom holds each action for (as `iu train
    --action-repeat`); steps and eval_every then count decisions, 200 / action_repeat an episode."""
    save_replay: bool = True
    """Keep the replay buffer in checkpoints (an exact resume; large for long runs)."""
    workers: int | None = None
    """Runs at a time: local worker processes, or the CPUs of a local Ray; default os.cpu_count().
    Each local worker (and each task of a local Ray) uses max(1, cores // workers) torch threads,
    a task on a Ray cluster 1 (the CPU it reserves); workers=1 runs in this process."""
    ray: str | None = None
    """None: local processes. "local": start a local Ray with `workers` CPUs. Otherwise the
    address of a Ray cluster to join (ray.init(address=...), e.g. "auto" or "ray://host:10001")."""
    out: str | None = None
    """Sweep folder; default sweeps/<experiment>."""
    agent: "AgentConfig | None" = None
    """Agent hyperparameters of every run (default: the default agent, `AgentConfig()`)."""
    env: str | None = None
    """A registered Gymnasium id to train on instead of the playroom (as `iu train --env`); the
    runs then compare head subsets (`heads`) instead of the preset's task counts."""
    env_kwargs: str | None = None
    """Keyword arguments of gymnasium.make for `env`, as a JSON object."""
    rewards: str | None = None
    """For `env`: module:function that computes the reward vector (as `iu train --rewards`)."""
    heads: list[str] | None = None
    """For `env`: the head subsets to compare, each names or indices separated by commas, or
    "all" (default ["all"]); each must hold the intentional head, and their sizes differ (a run
    folder is named by its head count)."""
    intentional: str | None = None
    """For `env`: the intentional head of every run, a name or an index (default the env's first)."""

    def _env_run(self, subset: str) -> "TrainConfig":
        """The TrainConfig of this env sweep's runs for one head subset, before seed and folder."""
        from iu.experiments.train import TrainConfig

        return TrainConfig(env=self.env, env_kwargs=self.env_kwargs, rewards=self.rewards,
                           heads=None if subset.strip() == "all" else subset, intentional=self.intentional,
                           steps=self.steps, eval_every=self.eval_every, out="-")

    def resolved(self) -> "SweepConfig":
        """A copy with the defaults that depend on the preset or the machine filled in."""
        experiment = presets.get(self.experiment)
        if self.env is not None:
            heads = list(self.heads or ["all"])
            intentional = self.intentional
            if intentional is None:  # the env's first head, followed in every subset
                from iu.experiments.train import make_env_factory

                env = make_env_factory(self._env_run("all"))()
                intentional = env.env_heads[0]
                env.close()
            self = dataclasses.replace(self, intentional=intentional)
            counts = [self._env_run(subset).resolved().tasks for subset in heads]
            if len(set(counts)) != len(counts):
                raise ValueError(f"--heads subsets must differ in size (a run folder is named by its head count): "
                                 f"{'; '.join(heads)} have {counts} heads")
            return dataclasses.replace(self, tasks=counts, heads=heads, schedules=list(self.schedules),
                                       workers=self.workers if self.workers is not None else (os.cpu_count() or 1),
                                       out=self.out or str(Path("sweeps") / self.env.replace("/", "-")))
        return dataclasses.replace(
            self,
            tasks=list(self.tasks) if self.tasks is not None else experiment.task_counts,
            schedules=list(self.schedules),
            workers=self.workers if self.workers is not None else (os.cpu_count() or 1),
            out=self.out or str(Path("sweeps") / self.experiment),
        )

    def validate(self) -> None:
        """Raise ValueError naming the first bad field."""
        experiment = presets.get(self.experiment)  # ValueError listing the presets
        if _not_int(self.seeds) or self.seeds < 1:
            raise ValueError(f"seeds must be a positive number of seeds, got {self.seeds!r}")
        if self.env is None and any(getattr(self, n) is not None for n in ("env_kwargs", "rewards", "heads",
                                                                           "intentional")):
            raise ValueError("--env-kwargs, --rewards, --heads and --intentional go with --env")
        if self.env is not None and self.heads is not None and not self.heads:
            raise ValueError("--heads must name at least one head subset")
        if self.env is not None and self.tasks is not None and (self.heads is None or len(self.tasks) != len(self.heads)):
            # (a resolved env sweep holds its subsets' head counts in tasks)
            raise ValueError("--tasks counts the playroom's streams; with --env give head subsets with --heads")
        if self.env is None and self.tasks is not None:
            if not self.tasks:
                raise ValueError("tasks must name at least one task count")
            for count in self.tasks:
                if _not_int(count) or count not in experiment.streams:
                    raise ValueError(
                        f"experiment {self.experiment!r} compares {experiment.task_counts} tasks; "
                        f"{count!r} is not one of them"
                    )
            if len(set(self.tasks)) != len(self.tasks):
                raise ValueError(f"tasks lists a task count twice: {self.tasks}")
        if not self.schedules:
            raise ValueError("schedules must name at least one schedule")
        known = _schedule_names()
        for name in self.schedules:
            if name not in known:
                raise ValueError(f"unknown schedule {name!r}; choose from {', '.join(known)}")
        if len(set(self.schedules)) != len(self.schedules):
            raise ValueError(f"schedules lists a schedule twice: {self.schedules}")
        episode = presets.decisions_per_episode(self.action_repeat)
        if self.env is not None and self.action_repeat != 1:
            raise ValueError("--action-repeat is a playroom option; it does not apply with --env")
        if self.behaviour_tasks is not None:
            from iu.agent.behaviour import SUBSET_SCHEDULES
            from iu.experiments.train import behaviour_heads, behaviour_task_names

            if not isinstance(self.behaviour_tasks, str):
                raise ValueError(f"behaviour_tasks must be tasks separated by ';', got {self.behaviour_tasks!r}")
            if not self.behaviour_tasks.strip(" ;"):
                raise ValueError("--behaviour-tasks must not be empty")
            other = [name for name in self.schedules if name not in SUBSET_SCHEDULES]
            if other:
                raise ValueError(f"--behaviour-tasks goes with the {', '.join(SUBSET_SCHEDULES)} schedules, "
                                 f"not {', '.join(other)}")
            if self.env is None:  # every task must be in some compared stream (a typo is not skipped)
                counts = self.tasks if self.tasks is not None else experiment.task_counts
                largest = experiment.tasks(max(counts))
                for name in behaviour_task_names(self.behaviour_tasks):
                    if not any(_holds(experiment.tasks(c), name) for c in counts):
                        raise ValueError(f"--behaviour-tasks names {name!r}, which none of the compared streams "
                                         f"has (the {max(counts)}-task stream: {'; '.join(largest)})")
                for count in counts:  # each run's part of the list, as its train will read it (no task twice)
                    stream = experiment.tasks(count)
                    behaviour_heads(stream_behaviour(self.behaviour_tasks, stream), stream)
        if _not_int(self.steps):
            raise ValueError(f"steps must be a positive integer, got {self.steps!r}")
        from iu.agent import AgentConfig
        from iu.agent.config import check_training_steps

        if self.env is not None:
            episode = 1  # an --env run ends at the first episode end from its budget on
        check_training_steps(self.steps, episode, self.agent if self.agent is not None else AgentConfig())
        if _not_int(self.eval_every) or self.eval_every < 1 or self.eval_every % episode:
            raise ValueError(
                f"eval_every must be a positive multiple of the episode length ({episode}), "
                f"got {self.eval_every!r}"
            )
        for name in ("eval_episodes", "eval_episodes_intentional"):
            value = getattr(self, name)
            if _not_int(value) or value < 1:
                raise ValueError(f"{name} must be at least 1, got {value!r}")
        if _not_int(self.eval_compose) or self.eval_compose < 0:
            raise ValueError(f"eval_compose must be a whole number of steps >= 0, got {self.eval_compose!r}")
        if self.workers is not None and (_not_int(self.workers) or self.workers < 1):
            raise ValueError(f"workers must be at least 1, got {self.workers!r}")
        if self.ray is not None and (not isinstance(self.ray, str) or not self.ray.strip()):
            raise ValueError(f'ray must be None, "local" or a Ray address, got {self.ray!r}')
        if self.out is not None and not str(self.out).strip():
            raise ValueError("out must be a folder name")
        if self.agent is not None and self.ray in (None, "local"):  # the runs train on this machine
            from iu.agent.config import check_device

            check_device(self.agent.device)

    def to_dict(self) -> dict[str, Any]:
        data = dataclasses.asdict(dataclasses.replace(self, agent=None))
        data["agent"] = dataclasses.asdict(self.agent) if self.agent is not None else None
        return data


def _not_int(value: Any) -> bool:
    return isinstance(value, bool) or not isinstance(value, int)


def _schedule_names() -> tuple[str, ...]:
    try:
        from iu.agent import SCHEDULES as registry

        return tuple(registry)
    except ImportError:
        return SCHEDULES


def _holds(stream: list[str], name: str) -> bool:
    """Whether `stream` has the task `name` (or an equivalent one); ValueError if it is no task."""
    from iu.tasks import find_task, parse

    try:
        parse(name)
    except ValueError as exc:
        raise ValueError(f"--behaviour-tasks: {name!r} is not a task: {exc}") from None
    try:
        find_task(stream, name)
    except ValueError:
        return False
    return True


def stream_behaviour(behaviour_tasks: str | None, stream: list[str]) -> str | None:
    """The part of `behaviour_tasks` (tasks separated by ';') that `stream` holds, in its order,
    as a run's --behaviour-tasks; None where it is None. ValueError if the stream holds none."""
    if behaviour_tasks is None:
        return None
    from iu.experiments.train import behaviour_task_names

    held = [name for name in behaviour_task_names(behaviour_tasks) if _holds(stream, name)]
    if not held:
        raise ValueError(f"the {len(stream)}-task stream holds none of --behaviour-tasks {behaviour_tasks!r}; "
                         f"compare only the streams that do (--tasks)")
    return ";".join(held)


def run_name(tasks: int, schedule: str, seed: int) -> str:
    """The run folder's name inside a sweep folder: k<K>-<schedule>-s<seed>."""
    return f"k{tasks}-{schedule}-s{seed}"


def threads_per_worker(workers: int) -> int:
    """Torch threads of each of `workers` local workers: the machine's cores shared out."""
    return max(1, (os.cpu_count() or 1) // max(1, workers))


def plan(config: SweepConfig) -> list["TrainConfig"]:
    """One TrainConfig per run, seed-major (every task count and schedule of seed 0 first, so an
    interrupted sweep holds whole seeds), with run folders <out>/k<K>-<schedule>-s<seed>."""
    from iu.agent import AgentConfig
    from iu.experiments.train import TrainConfig

    config.validate()
    config = config.resolved()
    agent = config.agent if config.agent is not None else AgentConfig()
    if agent.precision == "auto":  # one precision for all runs: the streams compare under it
        agent = dataclasses.replace(agent, precision=_sweep_precision(config, agent.device))
    threads = 1 if config.ray not in (None, "local") else threads_per_worker(config.workers)
    runs = []
    for seed in range(config.seeds):
        for schedule in config.schedules:
            if config.env is not None:
                for count, subset in zip(config.tasks, config.heads):
                    runs.append(dataclasses.replace(
                        config._env_run(subset), seed=seed, out=str(Path(config.out) / run_name(count, schedule, seed)),
                        eval_episodes=config.eval_episodes,
                        eval_episodes_intentional=config.eval_episodes_intentional,
                        eval_compose=config.eval_compose, schedule=schedule, save_replay=config.save_replay,
                        behaviour_tasks=config.behaviour_tasks, threads=threads, agent=agent).resolved())
                continue
            for count in config.tasks:
                runs.append(TrainConfig(
                    experiment=config.experiment,
                    tasks=count,
                    seed=seed,
                    steps=config.steps,
                    out=str(Path(config.out) / run_name(count, schedule, seed)),
                    eval_every=config.eval_every,
                    eval_episodes=config.eval_episodes,
                    eval_episodes_intentional=config.eval_episodes_intentional,
                    eval_compose=config.eval_compose,
                    schedule=schedule,
                    behaviour_tasks=stream_behaviour(config.behaviour_tasks,
                                                     presets.get(config.experiment).tasks(count)),
                    action_repeat=config.action_repeat,
                    save_replay=config.save_replay,
                    threads=threads,
                    agent=agent,
                ).resolved())
    return runs


def _sweep_precision(config: SweepConfig, device: str) -> str:
    """What precision "auto" stands for in this sweep: the one the runs already in its folder
    were started with, if any (so that rerunning the command continues them), else
    `resolve_precision` for its largest task count, on the machine that plans the sweep."""
    from iu.agent.config import resolve_precision

    for path in sorted(Path(config.out).glob(f"*/{CONFIG_NAME}")):
        stored = _read_json(path)
        precision = stored.get("agent", {}).get("precision") if isinstance(stored, dict) else None
        if precision in ("float32", "bfloat16"):
            return precision
    return resolve_precision("auto", max(config.tasks), device)


# --- the state of a run folder -----------------------------------------------------------------

# Fields of a run's config.json that may differ from the sweep's plan without making it another run.
_FREE_FIELDS = {"steps", "out", "threads", "save_replay", "eval_compose", "task_names", "intentional_index"}


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def run_step(run_dir: str | Path) -> int:
    """The last step a run folder has reached: progress.json, else the last metrics row, else 0."""
    from iu.experiments.train import PROGRESS_NAME

    run_dir = Path(run_dir)
    progress = _read_json(run_dir / PROGRESS_NAME)
    step = int(progress["step"]) if isinstance(progress, dict) and "step" in progress else 0
    return max(step, _last_evaluated_step(run_dir) or 0)


def _last_evaluated_step(run_dir: Path) -> int | None:
    """The step of metrics.jsonl's last row (the last checkpoint's), or None if unreadable."""
    from iu.experiments.train import METRICS_NAME

    try:
        lines = [line for line in (run_dir / METRICS_NAME).read_text().splitlines() if line.strip()]
        return int(json.loads(lines[-1])["step"]) if lines else 0
    except (OSError, ValueError, KeyError):
        return None


def run_status(config: "TrainConfig") -> str:
    """"done" (reached config.steps), "resume" (has a checkpoint) or "new"."""
    from iu.experiments.checkpoint import CHECKPOINT_NAME

    run_dir = Path(config.out)
    if run_step(run_dir) >= config.steps:
        return "done"
    if (run_dir / CHECKPOINT_NAME).is_file():
        return "resume"
    return "new"


def _check_same_run(config: "TrainConfig") -> None:
    """ValueError if the folder holds a run trained with another configuration."""
    stored = _read_json(Path(config.out) / CONFIG_NAME)
    if not isinstance(stored, dict):
        return
    planned = json.loads(json.dumps(config.to_dict()))
    # A run written before a run field existed was trained with that field's default (the
    # unresolved one: a field whose default `resolved()` fills in would need its resolved value).
    defaults = json.loads(json.dumps(type(config)().to_dict()))
    stored = {**{k: v for k, v in defaults.items() if k not in stored and k != "agent"}, **stored}
    if isinstance(stored.get("agent"), dict):
        # A run written before an agent field existed was trained with that field's value in its
        # preset (before presets, the paper agent's), and before the learner field, with the fast
        # learner.
        import dataclasses as _dc

        from iu.agent.config import stored_agent_config

        try:
            filled = _dc.asdict(stored_agent_config({"learner": "fast", **stored["agent"]}))
        except (TypeError, ValueError):
            filled = stored["agent"]  # unreadable: compared as it is, and so reported as different
        filled = json.loads(json.dumps(filled))
        asked = planned.get("agent")
        if isinstance(filled, dict) and isinstance(asked, dict) and \
                {**filled, "preset": None} == {**asked, "preset": None}:
            filled["preset"] = asked.get("preset")  # the values decide; the preset is their name
        stored = {**stored, "agent": filled}
    for key in sorted(set(planned) | set(stored)):
        if key in _FREE_FIELDS:
            continue
        old, new = stored.get(key), planned.get(key)
        if old != new:
            if isinstance(old, dict) and isinstance(new, dict):  # name the nested fields that differ
                diff = [f"{key}.{k}={old.get(k)!r} (asked: {new.get(k)!r})"
                        for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]
                what = ", ".join(diff)
            else:
                what = f"{key}={old!r} (asked: {new!r})"
            hint = ""
            if key == "agent" and isinstance(old, dict) and old.get("preset") != new.get("preset"):
                hint = f" (--agent {old.get('preset')} continues it)"
            raise ValueError(f"run folder {config.out} was trained with {what}{hint}; use another --out or "
                             f"delete the folder")


def _prepare_new(config: "TrainConfig") -> None:
    """Clear what a run that died before its first checkpoint left (so train starts it fresh)."""
    from iu.experiments.train import METRICS_NAME, PROGRESS_NAME

    run_dir = Path(config.out)
    for name in (METRICS_NAME, PROGRESS_NAME):
        path = run_dir / name
        if path.is_file() and (name == PROGRESS_NAME or not path.read_text().strip()):
            path.unlink()


def _rewind_progress(config: "TrainConfig") -> None:
    """A run to resume continues from its checkpoint, the step of its last evaluation row; its
    progress.json may be ahead of that (it is written every 1000 steps). Set it back, so the
    sweep's progress display starts from the steps that count and never runs backwards."""
    from iu.experiments.checkpoint import write_json
    from iu.experiments.train import PROGRESS_NAME

    run_dir = Path(config.out)
    progress = _read_json(run_dir / PROGRESS_NAME)
    step = _last_evaluated_step(run_dir)
    if step is not None and isinstance(progress, dict) and progress.get("step", 0) > step:
        write_json(run_dir / PROGRESS_NAME, {**progress, "step": step})


# --- running one run -------------------------------------------------------------------------


def _train_function(train_fn: Callable | None) -> Callable:
    if train_fn is not None:
        return train_fn
    from iu.experiments import train as train_module

    return train_module.train  # looked up at call time, so a monkeypatched train is used


def _set_threads(threads: int) -> None:
    if threads:
        import torch

        torch.set_num_threads(threads)


def _local_worker(index: int, config: "TrainConfig", threads: int, train_fn, queue) -> None:
    """Body of one spawned worker process: train one run, report None or the traceback."""
    try:
        _set_threads(threads)
        _train_function(train_fn)(config, resume=True, progress=False)
    except KeyboardInterrupt:
        queue.put((index, "interrupted"))
        return
    except BaseException:  # noqa: BLE001 - every error is the run's, reported to the driver
        queue.put((index, traceback.format_exc()))
        return
    queue.put((index, None))


def _small_files(run_dir: Path) -> dict[str, str]:
    from iu.experiments.train import METRICS_NAME, PROGRESS_NAME

    files = {}
    for name in (CONFIG_NAME, METRICS_NAME, PROGRESS_NAME):
        path = run_dir / name
        if path.is_file():
            files[name] = path.read_text()
    return files


def _ray_task(config: "TrainConfig", threads: int, train_fn, board) -> dict[str, Any]:
    """Body of one Ray task: train one run, return its small files (see the module docstring)."""
    import socket

    run_dir = Path(config.out)
    name = run_dir.name
    stop = threading.Event()

    def report() -> None:
        while not stop.wait(POLL_S):
            try:
                board.report.remote(name, run_step(run_dir))
            except Exception:  # noqa: BLE001 - progress is best effort
                pass

    if run_status(config) == "new":  # this node's disk may differ from the driver's
        _prepare_new(config)
    reporter = threading.Thread(target=report, daemon=True)
    reporter.start()
    try:
        _set_threads(threads)
        _train_function(train_fn)(config, resume=True, progress=False)
    finally:
        stop.set()
        reporter.join(timeout=5)
    return {"files": _small_files(run_dir), "host": socket.gethostname()}


class _Board:
    """A Ray actor that collects the runs' steps for the driver's progress display."""

    def __init__(self) -> None:
        self.steps: dict[str, int] = {}

    def report(self, name: str, step: int) -> None:
        self.steps[name] = step

    def snapshot(self) -> dict[str, int]:
        return dict(self.steps)


def _write_if_changed(path: Path, text: str) -> None:
    from iu.experiments.files import atomic_write_bytes

    try:
        if path.read_text() == text:
            return
    except OSError:
        pass
    atomic_write_bytes(path, text.encode())


# --- the sweep -------------------------------------------------------------------------------


class _Display:
    """The overall progress bar: steps of all runs, polled from their folders once a second."""

    def __init__(self, runs: list["TrainConfig"], enabled: bool):
        self.runs = runs
        self.total = sum(r.steps for r in runs)
        self.extra: dict[str, int] = {}  # steps reported by Ray tasks, by run folder name
        self.finished = self.failed = self.running = 0
        self.verb = "running"  # Ray: "submitted" (queued tasks count too)
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=self.total, initial=self.done_steps(), unit="step",
                            desc="sweep", dynamic_ncols=True, smoothing=0.05)
            self.refresh()

    def done_steps(self) -> int:
        done = 0
        for run in self.runs:
            step = self.extra.get(Path(run.out).name)
            if step is None:
                step = run_step(run.out)
            done += min(step, run.steps)
        return done

    def refresh(self) -> None:
        if self.bar is None:
            return
        self.bar.n = self.done_steps()
        self.bar.set_postfix_str(
            f"runs {self.finished}/{len(self.runs)} finished, {self.running} {self.verb}"
            + (f", {self.failed} failed" if self.failed else ""),
            refresh=False,
        )
        self.bar.refresh()

    def write(self, message: str, *, error: bool = False) -> None:
        if self.bar is not None:
            self.bar.write(message, file=sys.stderr if error else sys.stdout)
        elif error:
            print(message, file=sys.stderr)

    def close(self) -> None:
        if self.bar is not None:
            self.refresh()
            self.bar.close()


def _earlier_calls(manifest: Path) -> list[dict]:
    """The calls an existing sweep.json records (its earlier calls, then its own), oldest first;
    none for a missing or unreadable one (the run folders, not the manifest, are the record
    that `iu plot` reads)."""
    try:
        old = json.loads(manifest.read_text())
    except (OSError, ValueError):
        return []
    if not isinstance(old, dict):
        return []
    earlier = old.get("earlier_calls")
    earlier = earlier if isinstance(earlier, list) else []
    return [*earlier, {k: old.get(k) for k in ("config", "runs", "started", "finished")}]


class _Sweep:
    """Bookkeeping shared by the three ways of running: statuses, errors, the manifest."""

    def __init__(self, config: SweepConfig, runs: list["TrainConfig"], progress: bool):
        self.config = config
        self.dir = Path(config.out)
        self.runs = runs
        self.status = {Path(r.out).name: run_status(r) for r in runs}
        for run in runs:
            if self.status[Path(run.out).name] == "resume":
                _rewind_progress(run)
        self.failures: dict[Path, str] = {}
        self.display = _Display(runs, progress)
        self.display.finished = sum(s == "done" for s in self.status.values())
        self.started = time.strftime("%Y-%m-%dT%H:%M:%S")
        self.earlier_calls = _earlier_calls(self.dir / MANIFEST_NAME)

    def todo(self) -> list["TrainConfig"]:
        return [r for r in self.runs if self.status[Path(r.out).name] != "done"]

    def write_manifest(self, finished: bool = False) -> None:
        from iu.experiments.checkpoint import write_json

        write_json(self.dir / MANIFEST_NAME, {
            "config": self.config.to_dict(),
            "runs": [Path(r.out).name for r in self.runs],
            "status": self.status,
            "started": self.started,
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S") if finished else None,
            "earlier_calls": self.earlier_calls,
        })

    def started_run(self, run: "TrainConfig") -> None:
        name = Path(run.out).name
        if self.status[name] == "new":
            _prepare_new(run)
        self.status[name] = "running"
        self.display.running += 1
        self.display.refresh()

    def ended(self, run: "TrainConfig", error: str | None) -> None:
        name = Path(run.out).name
        self.display.running -= 1
        log = self.dir / ERRORS_DIR / f"{name}.txt"
        if error is None:
            self.status[name] = "done" if run_step(run.out) >= run.steps else "incomplete"
            if self.status[name] == "incomplete":
                error = f"train returned at step {run_step(run.out)} of {run.steps}"
        if error is None:
            self.display.finished += 1
            if log.exists():
                log.unlink()
            self.display.write(f"finished {run.out}")
        else:
            self.status[name] = "failed"
            self.display.failed += 1
            log.parent.mkdir(parents=True, exist_ok=True)
            log.write_text(error)
            last = error.strip().splitlines()[-1] if error.strip() else "unknown error"
            self.failures[Path(run.out)] = last
            self.display.write(f"run {run.out} failed: {last}  (traceback: {log})", error=True)
        self.write_manifest()
        self.display.refresh()


def run_sweep(config: SweepConfig, progress: bool = True, *, train_fn: Callable | None = None) -> Path:
    """Run (or continue) every run of the sweep; returns the sweep folder.

    Finished runs are skipped, runs with a checkpoint are resumed, the others started. A failing
    run does not stop the others; when all have ended, `SweepFailed` lists the failed ones.
    `train_fn` replaces `iu.experiments.train.train` (tests, dry runs); for worker processes and
    Ray it must be a module-level function (it is pickled by reference)."""
    config.validate()
    config = config.resolved()
    runs = plan(config)
    for run in runs:
        _check_same_run(run)
    if config.ray not in (None, "local"):
        check_ray_address(config.ray)  # before anything is written: a wrong address loses nothing
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    # One sweep per folder: the same command started twice would train every run twice over.
    with exclusive_lock(out / LOCK_NAME, f"sweep folder {out}"):
        return _run_sweep_locked(config, runs, progress, train_fn)


def _run_sweep_locked(config: SweepConfig, runs: list["TrainConfig"], progress: bool,
                      train_fn: Callable | None) -> Path:
    sweep = _Sweep(config, runs, progress)
    sweep.write_manifest()
    try:
        todo = sweep.todo()
        if todo:
            if config.ray is not None:
                _run_ray(sweep, todo, train_fn)
            elif config.workers == 1:
                _run_inline(sweep, todo, train_fn)
            else:
                _run_processes(sweep, todo, train_fn)
    except BaseException:  # interrupted (or a bug here): say so in the manifest, keep the runs
        sweep.status = {n: "interrupted" if s == "running" else s for n, s in sweep.status.items()}
        sweep.write_manifest()
        raise
    finally:
        sweep.display.close()
    sweep.write_manifest(finished=True)
    if sweep.failures:
        raise SweepFailed(sweep.dir, sweep.failures)
    return sweep.dir


def _run_inline(sweep: _Sweep, todo: list["TrainConfig"], train_fn) -> None:
    """workers=1: one run after another in this process, the display polled by a thread."""
    stop = threading.Event()

    def poll() -> None:
        while not stop.wait(POLL_S):
            sweep.display.refresh()

    poller = threading.Thread(target=poll, daemon=True)
    poller.start()
    try:
        fn = _train_function(train_fn)
        for run in todo:
            sweep.started_run(run)
            try:
                fn(run, resume=True, progress=False)
            except Exception:  # noqa: BLE001 - the run's error, reported; the sweep goes on
                sweep.ended(run, traceback.format_exc())
            else:
                sweep.ended(run, None)
    finally:
        stop.set()
        poller.join(timeout=5)


def _run_processes(sweep: _Sweep, todo: list["TrainConfig"], train_fn) -> None:
    """Local worker processes (spawn), at most `workers` at a time, one process per run, so that
    a run that crashes its process (or runs out of memory) takes no other run with it."""
    import multiprocessing as mp
    import queue as queue_module

    ctx = mp.get_context("spawn")
    results = ctx.Queue()
    workers = min(sweep.config.workers, len(todo))
    threads = threads_per_worker(sweep.config.workers)
    pending = list(enumerate(todo))
    active: dict[int, Any] = {}
    reported: dict[int, str | None] = {}
    try:
        while pending or active:
            while pending and len(active) < workers:
                index, run = pending.pop(0)
                sweep.started_run(run)
                proc = ctx.Process(target=_local_worker, name=f"iu-sweep-{Path(run.out).name}",
                                   args=(index, run, threads, train_fn, results))
                proc.start()
                active[index] = proc
            try:  # wait up to a poll interval for a result
                index, error = results.get(timeout=POLL_S)
                reported[index] = error
            except queue_module.Empty:
                pass
            while True:
                try:
                    index, error = results.get_nowait()
                except queue_module.Empty:
                    break
                reported[index] = error
            for index, proc in list(active.items()):
                if proc.exitcode is None and index not in reported:
                    continue
                proc.join()
                if index not in reported:  # exited without a word: look once more, then crash
                    try:
                        got, error = results.get(timeout=0.5)
                        reported[got] = error
                    except queue_module.Empty:
                        pass
                error = reported.pop(index, f"worker process died with exit code {proc.exitcode}")
                del active[index]
                sweep.ended(todo[index], error)
            sweep.display.refresh()
    finally:
        for proc in active.values():  # interrupted: the workers keep their last checkpoints
            if proc.is_alive():
                proc.terminate()
        for proc in active.values():
            proc.join(timeout=10)
        results.close()


RAY_CONNECT_TIMEOUT_S = 5.0


def check_ray_address(address: str) -> None:
    """ValueError at once if `address` names a host and port ("host:port", "ray://host:port")
    where nothing accepts a connection (Ray itself would retry for a minute or more). Other
    forms ("auto") are left to Ray."""
    import socket

    match = re.fullmatch(r"(?:ray://)?\[?([^\[\]/]+?)\]?:(\d+)", address.strip())
    if not match:
        return
    host, port = match[1], int(match[2])
    try:
        with socket.create_connection((host, port), timeout=RAY_CONNECT_TIMEOUT_S):
            pass
    except OSError as exc:
        raise ValueError(f"--ray {address}: nothing answers at {host}:{port} ({exc.strerror or exc}); "
                         f"start the cluster's head there, or give its address") from None


def _run_ray(sweep: _Sweep, todo: list["TrainConfig"], train_fn) -> None:
    """Ray tasks of one CPU each; the driver writes the small files each task returns."""
    try:
        import ray
    except ImportError:
        raise ValueError('--ray needs Ray: pip install "ray>=2.9" (or pip install -e ".[ray]")') from None

    config = sweep.config
    started_here = False
    if not ray.is_initialized():
        if config.ray == "local":
            ray.init(num_cpus=config.workers, include_dashboard=False, log_to_driver=True)
        else:
            ray.init(address=config.ray)
        started_here = True
    try:
        sweep.display.verb = "submitted"
        board = ray.remote(num_cpus=0)(_Board).remote()
        task = ray.remote(num_cpus=1)(_ray_task)
        threads = threads_per_worker(config.workers) if config.ray == "local" else 1
        refs = {}
        for run in todo:
            remote_run = dataclasses.replace(run, out=str(Path(run.out).resolve()))
            sweep.started_run(run)
            refs[task.remote(remote_run, threads, train_fn, board)] = run
        waiting = list(refs)
        try:
            while waiting:
                ready, waiting = ray.wait(waiting, num_returns=1, timeout=POLL_S)
                for ref in ready:
                    run = refs[ref]
                    try:
                        result = ray.get(ref)
                    except Exception as exc:  # noqa: BLE001 - RayTaskError carries the traceback
                        sweep.ended(run, _ANSI.sub("", str(exc)) or type(exc).__name__)
                        continue
                    apply_result(run, result)
                    sweep.ended(run, None)
                try:
                    sweep.display.extra.update(ray.get(board.snapshot.remote(), timeout=POLL_S))
                except Exception:  # noqa: BLE001 - progress is best effort
                    pass
                sweep.display.refresh()
        except BaseException:
            for ref in waiting:
                ray.cancel(ref, force=True)
            raise
    finally:
        if started_here:
            ray.shutdown()


_ANSI = re.compile(r"\x1b\[[0-9;]*m")


def apply_result(run: "TrainConfig", result: dict[str, Any]) -> None:
    """Write the small files a Ray task returned into the driver's run folder (a no-op when the
    task ran on this disk: files with the same content are left alone)."""
    for name, text in result["files"].items():
        _write_if_changed(Path(run.out) / name, text)


# --- the command line ------------------------------------------------------------------------


def _int_list(text: str, flag: str) -> list[int]:
    try:
        values = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise ValueError(f"{flag}: expected task counts separated by commas, like 1,6,18; got {text!r}") from None
    if not values:
        raise ValueError(f"{flag}: expected at least one task count, got {text!r}")
    return values


def _subsets(text: str) -> list[str]:
    """`--heads`'s head subsets, separated by ";"."""
    subsets = [part.strip() for part in text.split(";") if part.strip(" ,")]
    if not subsets:
        raise ValueError(f'--heads: expected head subsets separated by ";", like "goal1;all"; got {text!r}')
    return subsets


def _str_list(text: str, flag: str) -> list[str]:
    values = [part.strip() for part in text.split(",") if part.strip()]
    if not values:
        raise ValueError(f"{flag}: expected names separated by commas, got {text!r}")
    return values


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add `iu sweep` to the `iu` command line's subparsers; returns its parser."""
    from iu.experiments.cliargs import add_agent_flags

    experiments = ", ".join(f"{e.name} ({'/'.join(map(str, e.task_counts))} tasks)"
                            for e in presets.EXPERIMENTS.values())
    p = subparsers.add_parser(
        "sweep",
        help="run every task count x schedule x seed of an experiment, in parallel, resumably",
        description="Run one of the paper's experiments: every task count (and schedule) for "
        "several seeds, in local worker processes or on Ray. Run folders go to "
        "OUT/k<K>-<schedule>-s<seed>; running the same command again skips finished runs and "
        "continues unfinished ones from their checkpoints. Plot the result with `iu plot OUT`.",
        epilog=f"experiments: {experiments}. Example: iu sweep --experiment fig3-left --seeds 3 "
        "--steps 100000 --workers 6",
    )
    p.add_argument("--experiment", default=presets.DEFAULT_EXPERIMENT, metavar="NAME",
                   help=f"the paper's experiment, a preset: {', '.join(presets.EXPERIMENTS)} (default {presets.DEFAULT_EXPERIMENT})")
    p.add_argument("--seeds", type=int, default=3, metavar="N", help="seeds 0..N-1 of every task count (default 3)")
    p.add_argument("--tasks", metavar="K,K,...", default=None,
                   help="task counts to compare, separated by commas (default: all of the preset's)")
    p.add_argument("--schedule", "--schedules", dest="schedules", metavar="NAME,...", default="fixed",
                   help=f"behaviour schedules to compare, separated by commas: {', '.join(SCHEDULES)} (default fixed)")
    p.add_argument("--steps", type=int, default=None, metavar="S",
                   help="environment steps of every run (default 20000, a short run)")
    p.add_argument("--full", action="store_true",
                   help="train every run for the preset's full budget (1M steps)")
    p.add_argument("--eval-every", type=int, default=5_000, metavar="S",
                   help="steps between evaluations and checkpoints, a multiple of the episode: 200 steps, "
                   "200/N decisions with --action-repeat N (default 5000)")
    p.add_argument("--eval-episodes", type=int, default=10, metavar="N",
                   help="test episodes per unintentional head at each evaluation (default 10)")
    p.add_argument("--eval-episodes-intentional", type=int, default=50, metavar="N",
                   help="test episodes of the intentional head at each evaluation (default 50)")
    p.add_argument("--eval-compose", type=int, default=0, metavar="STEPS",
                   help="also test every head composed from all heads: its critic picks the acting head "
                   "every STEPS steps (default 0: not tested)")
    p.add_argument("--behaviour-tasks", default=None, metavar="T;T;...",
                   help="tasks separated by \";\" whose heads the segment, uniform and composed schedules "
                   "draw from (as iu train --behaviour-tasks); each run follows those of them its stream "
                   "holds (default: every head)")
    p.add_argument("--action-repeat", type=int, default=1, metavar="N",
                   help="control steps (0.05 s) the playroom holds each action for (as iu train "
                   "--action-repeat); --steps and --eval-every then count decisions (default 1)")
    p.add_argument("--no-save-replay", dest="save_replay", action="store_false",
                   help="leave the replay buffer out of checkpoints (smaller; a resume is then not exact)")
    p.add_argument("--workers", type=int, default=None, metavar="W",
                   help="runs at a time (default: the number of CPUs); 1 runs them in this "
                   "process. Runs start in order (seed 0 of every task count first); with more "
                   "workers than CPUs every run advances at once (one torch thread each), so the "
                   "seeds of an unfinished sweep stay level")
    p.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help='run on Ray: alone, a local Ray with W CPUs; or a cluster address such as '
                   '"auto" or "ray://head:10001" (checkpoints stay on the nodes\' disks)')
    p.add_argument("--out", default=None, metavar="DIR", help="sweep folder (default sweeps/EXPERIMENT, or sweeps/ENV)")
    p.add_argument("--env", default=None, metavar="ID",
                   help="a registered Gymnasium id instead of the playroom (as iu train --env, docs/api.md)")
    p.add_argument("--env-kwargs", default=None, metavar="JSON", help="with --env: keyword arguments of gymnasium.make")
    p.add_argument("--rewards", default=None, metavar="MODULE:FUNCTION",
                   help="with --env: the function that computes the reward vector")
    p.add_argument("--heads", default=None, metavar="SUBSET;SUBSET",
                   help='with --env: the head subsets to compare, separated by ";", each names or indices '
                   'separated by commas, or "all" (default all); for example "goal1;all" compares DDPG on '
                   "goal1 with the IU agent on every head")
    p.add_argument("--intentional", default=None, metavar="HEAD",
                   help="with --env: the intentional head, a name or an index (default the first)")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    own = {a.dest for a in p._actions}
    group = p.add_argument_group("agent hyperparameters (the same for every run)")
    agent_fields = add_agent_flags(group, skip=tuple(own))
    p.set_defaults(sweep_agent_fields=agent_fields)
    return p


def config_from_args(args: argparse.Namespace) -> SweepConfig:
    """The SweepConfig that parsed `iu sweep` arguments ask for; ValueError if they are bad."""
    from iu.experiments.cliargs import agent_from_args

    experiment = presets.get(args.experiment)
    if args.full and args.steps is not None:
        raise ValueError("give either --full or --steps, not both")
    steps = experiment.full_steps if args.full else (args.steps if args.steps is not None else 20_000)
    agent = agent_from_args(args, getattr(args, "sweep_agent_fields", []))
    if args.env is not None and args.tasks is not None:
        raise ValueError("--tasks counts the playroom's streams; with --env give head subsets with --heads")
    config = SweepConfig(
        experiment=args.experiment,
        seeds=args.seeds,
        tasks=_int_list(args.tasks, "--tasks") if args.tasks is not None else None,
        schedules=_str_list(args.schedules, "--schedule"),
        steps=steps,
        eval_every=args.eval_every,
        eval_episodes=args.eval_episodes,
        eval_episodes_intentional=args.eval_episodes_intentional,
        eval_compose=args.eval_compose,
        behaviour_tasks=args.behaviour_tasks,
        action_repeat=args.action_repeat,
        save_replay=args.save_replay,
        workers=args.workers,
        ray=args.ray,
        out=args.out,
        agent=agent,
        env=args.env,
        env_kwargs=args.env_kwargs,
        rewards=args.rewards,
        heads=_subsets(args.heads) if args.heads is not None else None,
        intentional=args.intentional,
    )
    config.validate()
    return config


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}" + ("" if n == 1 else "es" if noun.endswith("s") else "s")


def main(args: argparse.Namespace) -> int:
    """`iu sweep`: 0 when every run finished, 1 when some failed; ValueError for bad arguments."""
    config = config_from_args(args).resolved()
    runs = plan(config)
    where = f"Ray ({config.ray})" if config.ray else (
        "this process" if config.workers == 1 else _count(min(config.workers, len(runs)), "worker process"))
    print(f"sweep {config.env or config.experiment}: {_count(len(runs), 'run')} ({_count(len(config.tasks), 'task count')}"
          f" x {_count(len(config.schedules), 'schedule')} x {_count(config.seeds, 'seed')}, "
          f"{config.steps} {'steps' if config.action_repeat == 1 else 'decisions'} each) in {config.out}, on {where}")
    try:
        out = run_sweep(config, progress=not args.quiet)
    except SweepFailed as exc:
        print(str(exc), file=sys.stderr)
        print(f"rerun the same command to retry the failed runs (finished ones are kept); "
              f"tracebacks in {Path(config.out) / ERRORS_DIR}", file=sys.stderr)
        return 1
    print(f"sweep folder: {out}  (plot it: iu plot {out})")
    return 0
