#!/usr/bin/env python
"""Learn one task's head offline from a run's replay, by the run's update or a variant of it,
and play its greedy test episodes as it learns: does the replay hold the task, and which update
turns it into an actor?

    .venv/bin/python scripts/offline_head.py sweeps/learning/default-task-inputs-segment-fig5-left-k7-s0
    .venv/bin/python scripts/offline_head.py RUN_DIR --set behaviour_cloning=2.5 --updates 40000 --eval-every 10000
    .venv/bin/python scripts/offline_head.py RUN_DIR --set twin_critics=true --set target_noise=0.2 --set actor_delay=2

A one-head autograd learner with the run's agent configuration, without its imitation losses
(self-imitation, head imitation: the offline update is the TD3/DDPG one unless `--set` turns
them on) and with `--set FIELD=VALUE` for any `AgentConfig` field, reads the task's objects as
the run's head does (its input mask, or the whole observation with `--whole-observation`, and
the run's frozen observation statistics) and is trained on the checkpoint's replay, the task's
reward column only, for `--updates` updates of the run's batch size; every `--eval-every`
updates it plays the task's test episodes (those of `iu eval`, greedy). `--init fresh` (default)
starts its actor and critic from scratch, `--init run` from the run's own head for the task
(its actor from another task's head with `--actor-from`, or from a saved one-head actor with
`--actor-state`, e.g. `scripts/clone_scripted.py --save`'s). `--all-heads` learns every head of
the run together on every task's reward instead. No environment step adds to the replay, but
for `--add-composed STEPS`, played before training by the run's heads composed for the task by
its critic among the other heads: every difference between two updates is the update's.
Reads the checkpoint only; writes nothing but `--out`.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np


def parse_sets(pairs: list[str]) -> dict:
    """`FIELD=VALUE` pairs as AgentConfig field values (the field's own type)."""
    from iu.agent.config import AgentConfig

    fields = {f.name: f for f in dataclasses.fields(AgentConfig)}
    out = {}
    for pair in pairs:
        name, sep, value = pair.partition("=")
        if not sep or name not in fields:
            raise ValueError(f"--set needs FIELD=VALUE with an AgentConfig field, got {pair!r}")
        default = fields[name].default
        if isinstance(default, bool):
            if value.lower() not in ("true", "false"):
                raise ValueError(f"--set {name} takes true or false, got {value!r}")
            out[name] = value.lower() == "true"
        elif isinstance(default, (int, float, str)):
            try:
                out[name] = type(default)(value)
            except ValueError:
                raise ValueError(f"--set {name} takes a {type(default).__name__}, got {value!r}") from None
        else:
            raise ValueError(f"--set cannot set {name}")
    return out


def offline_learner(run, task: int, overrides: dict, init: str, seed: int, masked: bool = True,
                     actor_from: int | None = None, all_heads: bool = False):
    """An autograd learner of one head for `task`, with the run's configuration but for
    `overrides`, masked as the run's head is (with `masked`; else reading the whole observation)
    and reading the run's observation statistics. With `init` "run", its actor and critic start
    as the run's head for `task`, or its actor as the run's head `actor_from` (another task's
    actor, under `task`'s input mask). With `all_heads`, a learner of every head of the run
    instead (as the run's, or fresh), trained on every task's reward."""
    import torch

    from iu.agent.autograd import AutogradLearner

    base = run.learner
    # The run's imitation losses are off unless set again: they are the run's, not the update's.
    fields = {"learner": "autograd", "self_imitation": 0.0, "self_imitation_baseline": "critic",
              "head_imitation": 0.0, **({} if masked else {"head_inputs": "all"}), **overrides}
    cfg = dataclasses.replace(base.config, **fields)
    masks = base.state.actor.input_masks if masked else None
    if all_heads and actor_from is not None:
        raise ValueError("--actor-from starts one head; it does not go with --all-heads")
    if not all_heads and (cfg.bootstrap != "own" or cfg.head_imitation > 0):
        raise ValueError("bootstrap and head_imitation choose among the heads: they need --all-heads")
    if actor_from is not None and init != "run":
        raise ValueError("an actor from another head needs --init run")
    if masks is not None and not all_heads:
        masks = masks[task:task + 1]
    # bootstrap_heads "intentional" offline means the head under study (`task`), which need not be
    # the run's intentional head.
    learner = AutogradLearner(cfg, base.obs_dim, base.action_dim, base.num_heads if all_heads else 1, seed=seed,
                              input_masks=masks, intentional=task if all_heads else None)
    learner.obs_norm = base.obs_norm  # frozen: nothing calls observe()
    if init != "run":
        return learner
    s, r = learner.state, base.state
    if all_heads:  # every head of the run, as its own learner has them
        for net, src in ((s.actor, r.actor), (s.target_actor, r.target_actor), (s.critic, r.critic),
                         (s.target_critic, r.target_critic)):
            net.load_state_dict(src.state_dict())
        return learner
    with torch.no_grad():
        a = task if actor_from is None else actor_from
        for net, src, h in ((s.actor, r.actor, a), (s.target_actor, r.target_actor, a),
                            (s.critic, r.critic, task), (s.target_critic, r.target_critic, task)):
            for name, p in net.named_parameters():
                q = getattr(src, name)
                p.copy_(q[h:h + 1] if q.shape[0] == base.num_heads and p.shape[0] == 1 else q)
        run_masks = r.actor.input_masks
        if actor_from is not None and run_masks is not None and masked:
            # Columns the source head never read start at weight 0: the actor begins as that
            # head exactly, and learns to read them.
            unseen = (run_masks[actor_from] == 0) & (run_masks[task] > 0)
            for net in (s.actor, s.target_actor):
                net.w1[:, unseen] = 0.0
    return learner


def add_composed(run, replay, task: int, steps: int, hold: int = 10, seed: int = 0, progress: bool = True) -> dict:
    """Play `steps` environment steps (whole episodes) with the run's heads composed for `task`
    by its critic among the other heads (every `hold` steps, `argmax_{j != T} Q_T(s, mu_j(s))`),
    with the run's exploration noise, and add them to `replay` as training adds its own (the
    oldest overwritten once it is full). Returns how often each task was rewarded there."""
    from tqdm import tqdm

    from iu.agent.behaviour import make_exploration
    from iu.experiments.evaluate import ComposedPolicy

    env, learner = run.make_env(), run.learner
    noise = make_exploration(learner.config, learner.action_dim, seed)
    policy = ComposedPolicy(learner, hold, others_only=True)
    rewarded, done, episode = np.zeros(learner.num_heads), 0, 0
    bar = tqdm(total=steps, desc="composed steps added", disable=not progress, mininterval=5)
    while done < steps:
        obs, _ = env.reset(seed=int(np.random.SeedSequence([seed, episode]).generate_state(1)[0]))
        noise.reset()
        policy.start_episode()
        for t in range(env.episode_steps):
            action = noise(policy(obs[None], np.array([task]))[0])
            next_obs, _, terminated, truncated, info = env.step(action)
            end = terminated or truncated or t == env.episode_steps - 1
            replay.add(obs, action, info["rewards"], next_obs, terminated, last=end)
            rewarded += np.asarray(info["rewards"]) > 0
            done += 1
            obs = next_obs
            if end:
                break
        episode += 1
        bar.update(t + 1)
    bar.close()
    return {"steps": done, "episodes": episode, "rewarded": rewarded / max(done, 1)}


def measure(run_dir: Path, task: str | None, overrides: dict, init: str, updates: int, eval_every: int,
            episodes: int, seed: int = 0, eval_seed: int = 12345, progress: bool = True, masked: bool = True,
            composed_steps: int = 0, actor_from: str | None = None, all_heads: bool = False,
            actor_state: Path | None = None) -> dict:
    import torch
    from tqdm import tqdm

    from iu.agent.replay import ReplayBuffer
    from iu.experiments.checkpoint import load_replay
    from iu.experiments.evaluate import Evaluator
    from iu.experiments.run import load_run

    torch.set_num_threads(1)
    torch.manual_seed(seed)
    run = load_run(run_dir)
    head = run.intentional_index if task is None else run.head_index(task)
    replay_state = load_replay(run_dir)
    learner = offline_learner(run, head, overrides, init, seed, masked,
                               None if actor_from is None else run.head_index(actor_from), all_heads)
    if actor_state is not None:  # e.g. scripts/clone_scripted.py --save: a one-head actor of this shape
        if all_heads:
            raise ValueError("--actor-state is one head's actor; it does not go with --all-heads")
        state = torch.load(actor_state, map_location="cpu", weights_only=True)
        try:
            for net in (learner.state.actor, learner.state.target_actor):
                net.load_state_dict(state)
        except RuntimeError as e:
            raise ValueError(f"{actor_state} is not a one-head actor of this run's shape: {e}") from None
    col = head if all_heads else 0  # the task's head in the learner
    cfg, K = learner.config, run.learner.num_heads
    replay = ReplayBuffer(cfg.replay_size, learner.obs_dim, learner.action_dim, K, seed=seed,
                          n_step=cfg.n_step, gamma=cfg.gamma, rewarded_fraction=cfg.rewarded_fraction,
                          rare_share=cfg.rare_share, returns=cfg.self_imitation > 0)
    replay.load_state_dict(replay_state)
    replay.reseed(seed)  # the minibatches of this seed, not the run's next draws
    added = add_composed(run, replay, head, composed_steps, seed=seed, progress=progress) if composed_steps else None
    if added:
        replay_state = replay.state_dict()
    stored = ReplayBuffer.stored_transitions(replay_state)
    rewarded, probe_obs = stored["rewards"][:, head] > 0, stored["obs"]
    probe = np.random.default_rng(0).integers(len(probe_obs), size=2000)
    probe_x, probe_rewarded = learner._obs(probe_obs[probe]), rewarded[probe]
    evaluator = Evaluator(run.make_env, K, head, 1, episodes, heads=[head])

    def act(obs: np.ndarray, heads: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return learner.state.actor(learner._obs(obs))[:, col].cpu().numpy()

    rows = []

    def evaluate(done: int, losses: list[float]) -> None:
        result = evaluator.run(act, seed=eval_seed)
        with torch.no_grad():
            u = learner.state.actor.preactivations(probe_x)
            q = learner.state.critic(probe_x, torch.tanh(u))[:, col].cpu().numpy()
            u = u[:, col]
        rows.append({"updates": done, "reward": float(result.reward[head]), "success": float(result.success[head]),
                     "q_rewarded": float(q[probe_rewarded].mean()) if probe_rewarded.any() else float("nan"),
                     "q_unrewarded": float(q[~probe_rewarded].mean()),
                     "saturation": float((u.abs() > 3).float().mean()),
                     "critic_loss": float(np.mean(losses)) if losses else float("nan")})

    evaluate(0, [])
    losses: list[float] = []
    bar = tqdm(range(1, updates + 1), desc=f"offline {run.task_names[head]}", disable=not progress, mininterval=5)
    for n in bar:
        b = replay.sample(cfg.batch_size)
        if not all_heads:
            b = b._replace(rewards=b.rewards[:, head:head + 1],
                           returns=None if b.returns is None else b.returns[:, head:head + 1])
        losses.append(learner.update(b)["critic_loss"])
        if n % eval_every == 0 or n == updates:
            evaluate(n, losses)
            losses = []
            bar.set_postfix_str(f"test reward {rows[-1]['reward']:.3f}")
    return {"names": run.task_names, "head": head, "step": run.step, "rows": rows,
            "rewarded_share": float(rewarded.mean()), "size": len(rewarded), "masked": masked, "added": added,
            "actor_from": actor_from, "all_heads": all_heads,
            "actor_state": None if actor_state is None else str(actor_state),
            "imitation": cfg.self_imitation > 0 or cfg.head_imitation > 0,
            "fresh_critic2": cfg.twin_critics and init == "run"}


def table(run_dir: Path, m: dict, overrides: dict, init: str, episodes: int) -> str:
    name = m["names"][m["head"]]
    reads = "reading what the run's head reads" if m["masked"] else "reading the whole observation"
    sets = ", ".join(f"{k}={v}" for k, v in overrides.items()) or "none"
    if m.get("actor_from"):
        init = f"{init}, its actor from the run's {m['actor_from']} head"
    if m.get("actor_state"):
        init = f"{init}, its actor loaded from {m['actor_state']}"
    if m.get("fresh_critic2"):
        init = f"{init}, its second critic (twin_critics) from scratch"
    heads = (f"every head of the run, trained on every task's reward (the table: {name}'s head), init {init}"
             if m.get("all_heads") else f"one head, init {init}")
    lines = [f"{name} learned offline from the replay of {run_dir} at step {m['step']:,} ({m['size']:,} transitions, "
             f"{100 * m['rewarded_share']:.2f}% rewarded for it): {heads}, "
             f"{reads}, the run's agent{'' if m.get('imitation') else ' without its imitation losses'}, with "
             f"overrides: {sets}; {episodes} greedy test episodes per evaluation. Q(s, mu(s)) at 2000 replayed "
             "states, those where the task is rewarded and the others; saturation: the share of pre-tanh outputs "
             "past |u| = 3 there." + ("" if not m["added"] else
             f" Before training, {m['added']['steps']:,} steps ({m['added']['episodes']} episodes) of the run's heads "
             f"composed for {name} by its critic among the other heads (hold 10, the run's exploration noise) were "
             f"added to the replay; {100 * m['added']['rewarded'][m['head']]:.2f}% of them rewarded for it."), "",
             "| updates | test reward | ends rewarded | Q rewarded | Q unrewarded | saturation | TD loss |",
             "|---:|---:|---:|---:|---:|---:|---:|"]
    for r in m["rows"]:
        lines.append(f"| {r['updates']} | {r['reward']:.3f} | {r['success']:.2f} | {r['q_rewarded']:.1f} | "
                     f"{r['q_unrewarded']:.1f} | {r['saturation']:.2f} | {r['critic_loss']:.2f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("run", type=Path, metavar="RUN_DIR")
    p.add_argument("--task", help="the task whose head to learn (default: the run's intentional task)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="an AgentConfig field for the offline learner (repeatable), e.g. behaviour_cloning=2.5")
    p.add_argument("--init", choices=["fresh", "run"], default="fresh",
                   help="start from scratch (default) or from the run's head for the task")
    p.add_argument("--actor-from", metavar="TASK",
                   help="with --init run, start the actor as the run's head for TASK instead (the critic stays the task's)")
    p.add_argument("--actor-state", type=Path, metavar="FILE",
                   help="start the head's actor (and target actor) from this state_dict, e.g. clone_scripted.py --save's")
    p.add_argument("--all-heads", action="store_true",
                   help="learn every head of the run together (on every task's reward), not the task's alone")
    p.add_argument("--whole-observation", action="store_true",
                   help="the head reads the whole observation, even where the run's heads read their task's objects")
    p.add_argument("--add-composed", type=int, default=0, metavar="STEPS",
                   help="first add STEPS steps of the run's heads composed for the task by its critic "
                        "among the other heads (hold 10, with the run's exploration noise) to the replay")
    p.add_argument("--updates", type=int, default=40_000, help="updates (default 40000)")
    p.add_argument("--eval-every", type=int, default=10_000, help="updates between test evaluations (default 10000)")
    p.add_argument("--episodes", type=int, default=50, help="test episodes per evaluation (default 50)")
    p.add_argument("--seed", type=int, default=0, help="the offline learner's seed (default 0)")
    p.add_argument("--out", type=Path, help="also write the table to this file")
    args = p.parse_args(argv)
    if args.updates < 1 or args.eval_every < 1 or args.episodes < 1 or args.add_composed < 0:
        p.error("--updates, --eval-every and --episodes must be at least 1, --add-composed at least 0")
    from iu.experiments.files import print_table

    try:
        overrides = parse_sets(args.set)
        m = measure(args.run, args.task, overrides, args.init, args.updates, args.eval_every, args.episodes,
                    seed=args.seed, masked=not args.whole_observation, composed_steps=args.add_composed, actor_from=args.actor_from,
                    all_heads=args.all_heads, actor_state=args.actor_state)
    except (ValueError, FileNotFoundError) as e:
        print(f"offline_head: {e}", file=sys.stderr)
        return 2
    print_table(table(args.run, m, overrides, args.init, args.episodes), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
