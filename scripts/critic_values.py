#!/usr/bin/env python
"""Whether each head's critic tells its rewarded states from the others: Q at replayed states.

    .venv/bin/python scripts/critic_values.py sweeps/learning/default-task-inputs-segment-fig5-left-k7-s0
    .venv/bin/python scripts/critic_values.py RUN_DIR --window 40000 --states 3000 --out critic-values.md
    .venv/bin/python scripts/critic_values.py RUN_DIR --head-actions --states 2000

Loads the run's checkpoint (saved with its replay) and, at up to `--states` of the newest
`--window` stored transitions per group, splits them per head i by whether the transition's
reward r_i is positive. Per head and group: the share of the window in the group, the mean of
Q_i(s, mu_i(s)) (the head's own greedy action) and of Q_i(s, a) (the stored behaviour action),
and the mean discounted return of the stored rewards from s to the end of its episode. That
return is not the critic's target: the time limit bootstraps, so a value can exceed it by up to
gamma^(steps left) / (1 - gamma); it shows how much reward the behaviour collected from such
states. A critic that scores a head's rewarded states far above the others has learned what
the task rewards; a head that still scores 0 in test episodes then has an actor that does not
reach those states. With `--head-actions`, the intentional head's critic at every head's greedy
action instead: whether it tells one head's action from another's (the action gap that its
actor's gradient climbs). Reads the checkpoint only; writes nothing but `--out`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def _run_and_replay(run_dir: Path):
    """The loaded run and its checkpoint's stored transitions (one torch thread)."""
    import torch

    from iu.agent.replay import ReplayBuffer
    from iu.experiments.checkpoint import load_replay
    from iu.experiments.run import load_run

    torch.set_num_threads(1)
    run = load_run(run_dir)
    return run, ReplayBuffer.stored_transitions(load_replay(run_dir))


def critic_values(run_dir: Path, window: int, states: int, seed: int = 0) -> dict:
    """{"step", "gamma", "rows": one dict per head} for `run_dir` (see the module's docstring)."""
    import torch

    run, stored = _run_and_replay(run_dir)
    obs, action, rewards, episode_end = stored["obs"], stored["action"], stored["rewards"], stored["last"]
    if episode_end is None:
        raise ValueError(f"{run_dir}: its replay predates the episode-end column; retrain to read its returns")
    gamma, n = run.config.agent.gamma, len(rewards)
    lo = max(0, n - window)
    # A return needs only the later rows of its episode, all of them inside the newest window.
    returns = np.zeros_like(rewards)
    running = np.zeros(rewards.shape[1], np.float32)
    for j in range(n - 1, lo - 1, -1):
        if episode_end[j]:  # a time limit or a terminal
            running[:] = 0.0
        running = rewards[j] + gamma * running
        returns[j] = running
    learner, rng = run.learner, np.random.default_rng(seed)
    rows = []
    for i, task in enumerate(run.task_names):
        row = {"task": task}
        for group, rows_in in (("rewarded", np.flatnonzero(rewards[lo:, i] > 0) + lo),
                               ("not rewarded", np.flatnonzero(rewards[lo:, i] <= 0) + lo)):
            row[f"{group}: share"] = len(rows_in) / (n - lo)
            if not len(rows_in):
                row.update({f"{group}: Q(s, mu)": None, f"{group}: Q(s, a)": None, f"{group}: return": None})
                continue
            pick = rng.choice(rows_in, min(states, len(rows_in)), replace=False)
            x = torch.from_numpy(learner._obs_array(obs[pick]))
            with torch.no_grad():
                mu = torch.tanh(learner.state.actor.preactivations(x))
                q_mu = learner.state.critic(x, mu)[:, i]
                q_a = learner.state.critic(x, torch.from_numpy(action[pick]))[:, i]
            row.update({f"{group}: Q(s, mu)": q_mu.mean().item(), f"{group}: Q(s, a)": q_a.mean().item(),
                        f"{group}: return": float(returns[pick, i].mean())})
        rows.append(row)
    return {"step": run.step, "gamma": gamma, "rows": rows}


def head_action_values(run_dir: Path, window: int, states: int, seed: int = 0) -> dict:
    """{"step", "task", "rows"}: the intentional head's critic at every head's greedy action, at up
    to `states` of the newest `window` replayed states split by whether the intentional task's
    reward is positive. One row per group and head j: the mean of Q_I(s, mu_j(s)) and the share of
    the states where head j's action is the one Q_I values most; and per group the mean spread
    max_j - min_j, the gap that the critic's action gradient has to find."""
    import torch

    run, stored = _run_and_replay(run_dir)
    obs, rewards = stored["obs"], stored["rewards"]
    n, head = len(rewards), run.intentional_index
    lo = max(0, n - window)
    learner, rng = run.learner, np.random.default_rng(seed)
    rows = []
    for group, rows_in in (("rewarded", np.flatnonzero(rewards[lo:, head] > 0) + lo),
                           ("not rewarded", np.flatnonzero(rewards[lo:, head] <= 0) + lo)):
        if not len(rows_in):
            continue
        pick = rng.choice(rows_in, min(states, len(rows_in)), replace=False)
        x = torch.from_numpy(learner._obs_array(obs[pick]))
        with torch.no_grad():
            mu = learner.state.actor(x)  # (B, K, A)
            q = torch.stack([learner.state.critic(x, mu[:, j])[:, head] for j in range(mu.shape[1])], dim=1)
        best = np.bincount(q.argmax(dim=1).numpy(), minlength=q.shape[1]) / len(pick)
        spread = (q.amax(dim=1) - q.amin(dim=1)).mean().item()
        for j, task in enumerate(run.task_names):
            rows.append({"group": group, "states": len(pick), "head": task, "Q_I(s, mu_j)": q[:, j].mean().item(),
                         "best": float(best[j]), "spread": spread})
    return {"step": run.step, "task": run.task_names[head], "rows": rows}


def head_action_table(run_dir: Path, result: dict, window: int) -> str:
    lines = [f"The {result['task']} critic of {run_dir} at step {result['step']:,} at every head's greedy action: "
             f"the newest {window:,} replayed transitions, split by whether {result['task']} is rewarded "
             "(best: the share of the states where that head's action is the one the critic values most; spread: "
             "the mean over states of max_j - min_j).", "",
             "| states | n | head j | Q(s, mu_j(s)) | best | spread |", "|---|---:|---|---:|---:|---:|"]
    for r in result["rows"]:
        lines.append(f"| {r['group']} | {r['states']} | {r['head']} | {r['Q_I(s, mu_j)']:.1f} | {100 * r['best']:.1f}% "
                     f"| {r['spread']:.2f} |")
    return "\n".join(lines) + "\n"


def table(run_dir: Path, result: dict, window: int, states: int) -> str:
    keys = list(result["rows"][0])[1:]
    lines = [f"Critic values of {run_dir} at step {result['step']:,}: the newest {window:,} replayed transitions, "
             f"split per head by whether its reward is positive (up to {states:,} states per group; return: the "
             f"stored rewards' discounted sum to the episode's end, gamma {result['gamma']:g}).", "",
             "| task | " + " | ".join(keys) + " |", "|---|" + "---:|" * len(keys)]
    for r in result["rows"]:
        cells = ["-" if r[key] is None else f"{100 * r[key]:.1f}%" if key.endswith("share") else f"{r[key]:.1f}"
                 for key in keys]
        lines.append(f"| {r['task']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("run", type=Path, metavar="RUN_DIR")
    p.add_argument("--window", type=int, default=40_000, help="newest stored transitions to read (default 40000)")
    p.add_argument("--states", type=int, default=3000, help="states per head and group (default 3000)")
    p.add_argument("--out", type=Path, help="also write the table to this file")
    p.add_argument("--head-actions", action="store_true",
                   help="instead: the intentional head's critic at every head's greedy action")
    args = p.parse_args(argv)
    if args.window < 1 or args.states < 1:
        p.error(f"--window and --states must be at least 1, got {args.window} and {args.states}")
    try:
        if args.head_actions:
            text = head_action_table(args.run, head_action_values(args.run, args.window, args.states), args.window)
        else:
            text = table(args.run, critic_values(args.run, args.window, args.states), args.window, args.states)
    except (ValueError, FileNotFoundError) as e:
        print(f"critic_values: {e}", file=sys.stderr)
        return 2
    from iu.experiments.files import print_table

    print_table(text, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
