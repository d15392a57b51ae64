#!/usr/bin/env python
"""Each head's share of the gradient into the shared layers, at a run's checkpoint.

    .venv/bin/python scripts/gradient_shares.py RUN_DIR
    .venv/bin/python scripts/gradient_shares.py RUN_DIR --batches 20 --out gradient-shares.md

The critic's shared trunk (w1, b1, w2, b2) gets the sum over heads of each head's TD-loss
gradient (eq. 2-3), the actor's shared torso the sum of each head's eq.-4 gradient (with the
run's pre-activation or action penalty, and its head weights, `--intentional-weight`). Both
are taken at the checkpoint, on `--batches` minibatches of the run's batch size drawn from its
replay, and averaged over them (Adam's first moment follows such an average). Per head i and
shared part, with g_i head i's averaged gradient and G = sum_j g_j:

- `norm share`: |g_i| / sum_j |g_j|;
- `projected share`: g_i . G / |G|^2, head i's part of the summed gradient's direction (the
  shares sum to 1; 1/K each where every head pulls alike);
- `cos`: the cosine of g_i and G (head i pulling with the others, > 0, or against them).

Where the intentional head's projected share is small, the shared layers are shaped by the
other heads. Reads the checkpoint only; writes nothing but `--out`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

SHARED = ("w1", "b1", "w2", "b2")


def _flat(grads) -> "np.ndarray":
    return np.concatenate([g.detach().reshape(-1).double().numpy() for g in grads if g is not None])


def head_gradients(run_dir: Path, batches: int, seed: int = 0) -> dict:
    """{"step", "tasks", "intentional", "critic": (K, P) and "actor": (K, P') averaged
    per-head gradients of the shared layers} at `run_dir`'s checkpoint."""
    import torch

    from iu.agent.losses import action_penalty, td_target
    from iu.agent.replay import ReplayBuffer
    from iu.experiments.checkpoint import load_replay
    from iu.experiments.run import load_run

    torch.set_num_threads(1)
    run = load_run(run_dir)
    learner, cfg = run.learner, run.learner.config
    s, K = learner.state, learner.num_heads
    replay = ReplayBuffer(cfg.replay_size, learner.obs_dim, learner.action_dim, K, seed=seed,
                          n_step=cfg.n_step, gamma=cfg.gamma)
    replay.load_state_dict(load_replay(run_dir))
    replay.reseed(seed)  # the minibatches of this seed, not the run's next draws
    weights = getattr(learner, "head_weights", None)
    weights = torch.ones(K) if weights is None else weights
    critic_params = [p for n, p in s.critic.named_parameters() if n in SHARED]
    actor_params = [p for n, p in s.actor.named_parameters() if n in SHARED]
    critic_g = actor_g = 0.0
    for _ in range(batches):
        b = learner.normalised(replay.sample(cfg.batch_size))
        obs, action = b.obs, b.action
        with torch.no_grad():  # every head bootstraps from its own target action (the default bootstrap)
            next_q = s.target_critic(b.next_obs, s.target_actor(b.next_obs))
            y = td_target(b.rewards, next_q, 1.0 - b.terminal, cfg.gamma, b.steps, learner.target_bounds)
        q = s.critic(obs, action)
        # eq. 2-3 per head: w_i (1/B) sum_j (y_j^i - Q_i)^2
        losses = ((y - q).square().mean(dim=0) * weights).unbind(0)
        critic_g = critic_g + np.stack([_flat(torch.autograd.grad(l, critic_params, retain_graph=True,
                                                                  allow_unused=True)) for l in losses])
        actions, u = s.actor.actions_and_preactivations(obs)
        q_own = s.critic(obs, actions)
        per_head = []
        for i in range(K):  # eq. 4 for head i, with its share of the run's penalty
            loss = -weights[i] * q_own[:, i].mean()
            if cfg.preact_l2 > 0:
                loss = loss + action_penalty(u[:, i:i + 1], obs.shape[0], learner.action_dim, cfg.preact_l2)
            if cfg.action_l2 > 0:
                loss = loss + action_penalty(actions[:, i:i + 1], obs.shape[0], learner.action_dim, cfg.action_l2)
            per_head.append(_flat(torch.autograd.grad(loss, actor_params, retain_graph=True, allow_unused=True)))
        actor_g = actor_g + np.stack(per_head)
    return {"step": run.step, "tasks": list(run.task_names), "intentional": run.intentional_index,
            "critic": critic_g / batches, "actor": actor_g / batches}


def shares(g: "np.ndarray") -> dict[str, "np.ndarray"]:
    """Per-row norm share, projected share and cosine of the rows of `g` (K, P) against their sum."""
    total = g.sum(axis=0)
    norms = np.linalg.norm(g, axis=1)
    dots = g @ total
    return {"norm share": norms / norms.sum(), "projected share": dots / float(total @ total),
            "cos": dots / np.maximum(norms * np.linalg.norm(total), 1e-300)}


def table(measured: dict) -> str:
    parts = {name: shares(measured[name]) for name in ("critic", "actor")}
    i, K = measured["intentional"], len(measured["tasks"])
    lines = [f"Step {measured['step']:,}, {K} heads (1/K = {1 / K:.3f}); intentional head: "
             f"{measured['tasks'][i]}: critic trunk projected share {parts['critic']['projected share'][i]:.3f}, "
             f"actor torso {parts['actor']['projected share'][i]:.3f}.", "",
             "| head | critic trunk: norm share | projected share | cos | actor torso: norm share | projected share | cos |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for k, task in enumerate(measured["tasks"]):
        mark = " (intentional)" if k == i else ""
        cells = [f"{parts[n][c][k]:.3f}" for n in ("critic", "actor") for c in ("norm share", "projected share", "cos")]
        lines.append(f"| {task}{mark} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    parser.add_argument("run", type=Path, help="a run folder with a checkpoint (saved with its replay)")
    parser.add_argument("--batches", type=int, default=20, help="minibatches averaged (default 20)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the minibatches drawn (default 0)")
    parser.add_argument("--out", type=Path, help="also write the table to this Markdown file")
    args = parser.parse_args(argv)
    if args.batches < 1:
        parser.error(f"--batches must be at least 1, got {args.batches}")
    try:
        text = table(head_gradients(args.run, args.batches, args.seed))
    except (FileNotFoundError, ValueError) as e:
        print(f"gradient_shares.py: {e}", file=sys.stderr)
        return 2
    print(text, end="")
    if args.out is not None:
        args.out.write_text(f"`scripts/gradient_shares.py {args.run} --batches {args.batches} --seed {args.seed}`\n\n{text}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
