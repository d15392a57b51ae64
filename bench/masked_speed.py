"""Updates per second of heads that read their task's objects (`--head-inputs task`).

    python -m bench.masked_speed                      # fig5-left's 7 and 43 tasks, batch 64
    python -m bench.masked_speed --experiment fig3-right --tasks 12 36 --seconds 6
    python -m bench.masked_speed --preact-l2 0.01          # the agent fig5-left's current result trains

The masked agent trains with the autograd learner: its shared layers run once per distinct
input mask (M of them), each head's part on its mask's features. It is timed against the same
autograd learner without masks (every head reads the whole observation: one pass of the shared
layers), on the same fixed batch of the playroom's dimensions, in alternating rounds within one
process, so that the ratio holds on a shared, noisy machine; the rate reported is the median
over rounds. The ratio is what the masks cost; with M masks the shared layers' matmuls alone
are M times the unmasked learner's. On the CPU (`python -m bench --device` does not move it).
"""

from __future__ import annotations

import argparse
import dataclasses

import torch

from bench.learner_speed import _batch, alternating_rates
from iu.agent import make_learner
from iu.agent.config import AgentConfig
from iu.experiments.train import TrainConfig, head_input_masks, make_env_factory


def measure(experiment: str, K: int, batch: int = 64, seconds: float = 4.0, rounds: int = 5,
            preact_l2: float = 0.0) -> dict:
    """Updates per second of the default agent with and without `head_inputs="task"` on
    `experiment`'s first K tasks; `preact_l2`: with the pre-activation penalty (fig5-left's
    trained agent has 0.01), whose actor step is its own path."""
    agent = AgentConfig(batch_size=batch, precision="float32", head_inputs="task", learner="autograd",
                        preact_l2=preact_l2)
    env = make_env_factory(TrainConfig(experiment=experiment, tasks=K, agent=agent).resolved())()
    masks = head_input_masks(agent, env)
    D, A = env.observation_space.shape[0], env.action_space.shape[0]
    masked = make_learner(agent, D, A, K, seed=0, input_masks=masks)
    plain = make_learner(dataclasses.replace(agent, head_inputs="all"), D, A, K, seed=0)
    b = _batch(K, batch, D, A)
    rates = alternating_rates({"masked_updates_per_s": lambda: masked.update(b),
                               "unmasked_updates_per_s": lambda: plain.update(b)}, seconds, rounds)
    out = {"experiment": experiment, "K": K, "batch": batch, "preact_l2": preact_l2, "masks": int(masked.state.critic.mask_groups.shape[0]),
           "device": "cpu", "threads": torch.get_num_threads(), **rates}
    out["masked_ms"] = 1e3 / out["masked_updates_per_s"]
    out["ratio"] = out["masked_updates_per_s"] / out["unmasked_updates_per_s"]
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--experiment", default="fig5-left")
    p.add_argument("--tasks", type=int, nargs="+", default=[7, 43])
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--seconds", type=float, default=4.0, help="per learner per configuration")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--preact-l2", type=float, default=0.0, help="the pre-activation penalty's weight (default 0)")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    penalty = f", --preact-l2 {args.preact_l2:g}" if args.preact_l2 else ""
    print(f"torch {torch.__version__}, {args.threads} thread(s); autograd learner, default agent{penalty}, float32")
    print(f"{'experiment':>10} {'K':>3} {'masks':>5} {'masked/s':>9} {'ms':>6} {'unmasked/s':>10} {'ratio':>6}")
    for K in args.tasks:
        r = measure(args.experiment, K, args.batch, args.seconds, preact_l2=args.preact_l2)
        print(f"{r['experiment']:>10} {K:>3} {r['masks']:>5} {r['masked_updates_per_s']:>9.1f} {r['masked_ms']:>6.1f} "
              f"{r['unmasked_updates_per_s']:>10.1f} {r['ratio']:>6.2f}", flush=True)


if __name__ == "__main__":
    main()
