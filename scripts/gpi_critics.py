#!/usr/bin/env python
"""Generalised policy improvement over a run's heads: fit, on the run's replay, the value of one
task under each head's policy, then play the task by switching to the head valued most.

    .venv/bin/python scripts/gpi_critics.py sweeps/learning/default-task-inputs-segment-fig5-left-k7-s0
    .venv/bin/python scripts/gpi_critics.py RUN_DIR --task gather_to_pad --updates 20000 --holds 1,10 --out gpi.md

A run's critic i values task i under head i's own policy (`Q_i(s, a)`, then `mu_i`), and its
actor was trained to maximise that critic, so it sits where the critic errs upward. This script
learns, for the task T (default the intentional one), K evaluation critics `Q_T^j(s, a)`: the
value of T's reward when head j's greedy actor acts after `a` (Barreto et al. 2017's GPI with
the heads as the policies). They are fitted off-policy on the checkpoint's replay with every
actor frozen, by the run's TD update (its gamma, n-step returns, clipped targets, critic
learning rate, tau and replay sampling; one critic per head and no L2, whatever the run's
twin_critics and critic_l2), each warm-started from T's critic (`--init task`) or from scratch
(`--init fresh`), and masked to T's objects when the run's heads are. Then T's test episodes
(those of `iu eval`) are played composed: every `hold` steps the head `argmax_j Q_T^j(s, mu_j(s))`
acts until the next choice, among every head and among the other heads (T's own actor left
out). Reports per hold the test reward (share ending rewarded), how often each head was chosen,
and the critics' mean value at replayed states. Reads the checkpoint only; writes nothing but
`--out` (and `--save`: the fitted critics' state_dict).
"""

from __future__ import annotations

import argparse
import copy
import sys
from pathlib import Path

import numpy as np


def fit_task_critics(run, replay_state: dict, task: int, updates: int, batch_size: int, init: str,
                     seed: int = 0):
    """The K critics `Q_T^j` (one torch Critic with K heads, head j for head j's policy), fitted
    for `updates` TD steps on the replay; returns (critics, final TD loss)."""
    import torch

    from iu.agent.losses import return_bounds, td_loss, td_target
    from iu.agent.networks import Critic
    from iu.agent.replay import ReplayBuffer

    learner, cfg = run.learner, run.learner.config
    K, critic = learner.num_heads, learner.state.critic
    masks = None if critic.input_masks is None else critic.input_masks[task:task + 1].repeat(K, 1)
    torch.manual_seed(seed)
    q = Critic(learner.obs_dim, learner.action_dim, K, critic.hidden, critic.form, input_masks=masks)
    if init == "task":  # every head starts as T's critic (the trunk is shared by every head anyway)
        with torch.no_grad():
            for name in ("w1", "b1", "w2", "b2"):
                if getattr(critic, name) is not None:
                    getattr(q, name).copy_(getattr(critic, name))
            for name in ("u", "c", "v", "d"):
                getattr(q, name).copy_(getattr(critic, name)[task:task + 1].expand_as(getattr(q, name)))
    target = copy.deepcopy(q).requires_grad_(False)
    replay = ReplayBuffer(cfg.replay_size, learner.obs_dim, learner.action_dim, K, seed=seed,
                          n_step=cfg.n_step, gamma=cfg.gamma, rewarded_fraction=cfg.rewarded_fraction,
                          rare_share=cfg.rare_share)
    replay.load_state_dict(replay_state)
    replay.reseed(seed)  # the minibatches of this seed, not the run's next draws
    if not len(replay):
        raise ValueError("the checkpoint's replay is empty")
    optimiser = torch.optim.Adam(q.parameters(), lr=cfg.critic_lr)
    bounds = return_bounds(cfg.reward_min, cfg.reward_max, cfg.gamma) if cfg.target_clip else None
    actor, loss = learner.state.actor, float("nan")
    for _ in range(updates):
        b = learner.normalised(replay.sample(batch_size))
        with torch.no_grad():  # head j bootstraps from head j's own action at the next state
            y = td_target(b.rewards[:, task:task + 1].expand(-1, K), target(b.next_obs, actor(b.next_obs)),
                          1.0 - b.terminal, cfg.gamma, b.steps, bounds)
        step_loss = td_loss(q(b.obs, b.action), y)
        optimiser.zero_grad()
        step_loss.backward()
        optimiser.step()
        with torch.no_grad():
            for p, p_target in zip(q.parameters(), target.parameters()):
                p_target.lerp_(p, cfg.tau)
        loss = step_loss.item()
    return q.requires_grad_(False), loss


def gpi_choice(learner, critics, task: int, others_only: bool):
    """`choose(obs, heads)` for ComposedPolicy: per row, `argmax_j Q_T^j(s, mu_j(s))` (j != T
    with `others_only`); every row must be one of T's episodes."""
    import torch

    def choose(obs: np.ndarray, heads: np.ndarray) -> np.ndarray:
        if (np.asarray(heads) != task).any():
            raise ValueError(f"the GPI critics value task {task} only; rows of other heads were given")
        x = learner._obs(obs)
        with torch.no_grad():
            values = critics(x, learner.state.actor(x))  # (N, K): head j's value at its own action
        if others_only:
            values[:, task] = -float("inf")
        return values.argmax(1).cpu().numpy()

    return choose


def measure(run_dir: Path, task: str | None, updates: int, batch_size: int, init: str, holds: list[int],
            episodes: int, seed: int = 12345, save: Path | None = None) -> dict:
    import torch

    from iu.agent.replay import ReplayBuffer
    from iu.experiments.checkpoint import load_replay
    from iu.experiments.evaluate import ComposedPolicy, Evaluator
    from iu.experiments.run import load_run

    torch.set_num_threads(1)
    run = load_run(run_dir)
    head = run.intentional_index if task is None else run.head_index(task)
    replay_state = load_replay(run_dir)
    critics, loss = fit_task_critics(run, replay_state, head, updates, batch_size, init)
    if save:
        torch.save(critics.state_dict(), save)
    K = len(run.task_names)
    stored = ReplayBuffer.stored_transitions(replay_state)["obs"]
    sample = run.learner._obs(stored[np.random.default_rng(0).integers(len(stored), size=2000)])
    with torch.no_grad():
        mean_values = critics(sample, run.learner.state.actor(sample)).mean(0).cpu().numpy()
    evaluator = Evaluator(run.make_env, K, head, 1, episodes, heads=[head])
    rows = []
    for others_only in (False, True):
        for hold in holds:
            policy = ComposedPolicy(run.learner, hold, choose=gpi_choice(run.learner, critics, head, others_only))
            result = evaluator.run(policy, seed=seed)
            rows.append({"among": "the other heads" if others_only else "every head", "hold": hold,
                         "reward": float(result.reward[head]), "success": float(result.success[head]),
                         "chosen": policy.counts[head] / policy.counts[head].sum()})
    return {"names": run.task_names, "head": head, "step": run.step, "loss": loss, "values": mean_values, "rows": rows}


def table(run_dir: Path, m: dict, updates: int, init: str, episodes: int) -> str:
    names, head = m["names"], m["head"]
    lines = [f"GPI over the heads of {run_dir} at step {m['step']:,} for {names[head]}: {updates} TD updates of the "
             f"evaluation critics (init {init}; last TD loss, summed over the {len(names)} critics: {m['loss']:.2f}); {episodes} test episodes. Head indices: "
             + ", ".join(f"{i} {n}" for i, n in enumerate(names)) + ".", "",
             "Mean Q_T^j(s, mu_j(s)) at 2000 replayed states: "
             + ", ".join(f"{i}: {v:.1f}" for i, v in enumerate(m["values"])) + ".", "",
             "| chosen among | hold | test reward | ends rewarded | share of choices per head |", "|---|---:|---:|---:|---|"]
    for r in m["rows"]:
        lines.append(f"| {r['among']} | {r['hold']} | {r['reward']:.3f} | {r['success']:.2f} | "
                     + " ".join(f"{c:.2f}" for c in r["chosen"]) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("run", type=Path, metavar="RUN_DIR")
    p.add_argument("--task", help="the task to improve (default: the run's intentional task)")
    p.add_argument("--updates", type=int, default=20_000, help="TD updates of the evaluation critics (default 20000)")
    p.add_argument("--batch-size", type=int, default=256, help="transitions per update (default 256)")
    p.add_argument("--init", choices=["task", "fresh"], default="task",
                   help="start every evaluation critic as the task's critic (default) or from scratch")
    p.add_argument("--holds", default="1,5,10,20,40", metavar="N,N,...",
                   help="steps each choice is held, separated by commas (default 1,5,10,20,40)")
    p.add_argument("--episodes", type=int, default=50, help="test episodes (default 50)")
    p.add_argument("--save", type=Path, help="write the fitted critics' state_dict here")
    p.add_argument("--out", type=Path, help="also write the table to this file")
    args = p.parse_args(argv)
    try:
        holds = [int(h) for h in args.holds.split(",")]
    except ValueError:
        p.error(f"--holds must be whole numbers separated by commas, got {args.holds!r}")
    if min(holds) < 1 or args.episodes < 1 or args.batch_size < 1 or args.updates < 0:
        p.error("--holds, --episodes and --batch-size must be at least 1, --updates at least 0")
    from iu.experiments.files import print_table

    try:
        m = measure(args.run, args.task, args.updates, args.batch_size, args.init, holds, args.episodes,
                    save=args.save)
    except (ValueError, FileNotFoundError) as e:
        print(f"gpi_critics: {e}", file=sys.stderr)
        return 2
    print_table(table(args.run, m, args.updates, args.init, args.episodes), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
