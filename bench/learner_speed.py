"""Learner updates per second: the stacked-head learner against the per-head-loop reference.

    python -m bench.learner_speed                 # K = 1, 18, 43 at batch 64 and 256
    python -m bench.learner_speed --heads 43 --batches 64 --seconds 4 --precision bfloat16

The stacked learner is also timed with its fused critic kernel switched off ("unfused",
`iu.agent.kernels.use_kernels(False)`). All learners start from the same weights and update on
the same fixed batch, in alternating rounds within one process, so that their ratios hold on a
shared, noisy machine; the rate reported is the median over rounds. `flops_per_update` counts the matmul FLOPs of one update
analytically (2 per multiply-add: forward, weight gradients, and the input gradients the
update needs); elementwise work is not counted. The limit (`limit=True`) is the machine's own:
one plain float32 square matmul of the same FLOPs as an update, timed in the same alternating
rounds as the learners (so that a slow spell of this shared machine falls on both), its rate in
matmuls per second read as updates per second.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time
from typing import Callable

import torch

from iu.agent.config import AgentConfig, resolve_precision
from iu.agent.learner import Learner
from iu.agent import kernels
from iu.agent.reference import ReferenceLearner
from iu.agent.replay import Batch

THREADS = 2


def flops_per_update(K: int, batch: int, obs_dim: int = 8, action_dim: int = 2,
                     actor_hidden: int = 200, critic_hidden: int = 400, critic_form: str = "preactivation") -> int:
    """Matmul FLOPs of one `Learner.update` (see the module docstring)."""
    O, A, Ha, Hc = obs_dim, action_dim, actor_hidden, critic_hidden
    actor = 2 * (O * Ha + Ha * Ha + K * Ha * Ha + K * Ha * A)  # forward, per sample
    trunk = 2 * (O * Hc + Hc * Hc)
    heads = 2 * (K * A * Hc + K * Hc) + (2 * K * Hc if critic_form == "additive" else 0)
    critic = trunk + heads
    target = actor + critic  # mu'(s') and Q'(s', mu'(s')), no gradient
    # Critic loss: forward, weight gradients (= forward), input gradients except into s and a_j.
    critic_step = critic + critic + (critic - 2 * O * Hc - 2 * K * A * Hc)
    # Actor loss: actor forward, critic trunk (no grad) and heads, dQ/da through the heads'
    # output and action layers, then the actor's weight and input gradients (not into s).
    actor_step = actor + trunk + heads + 2 * K * Hc * (1 + A) + actor + (actor - 2 * O * Ha)
    return batch * (target + critic_step + actor_step)


def square_matmul(flops: float, device: str = "cpu") -> Callable[[], object]:
    """One float32 matmul of two n x n matrices with 2 n^3 as close to `flops` as can be, on
    `device` (on a GPU each call waits for the result, as the learner's `.item()` does)."""
    n = max(16, round((flops / 2) ** (1 / 3)))
    a, b, out = (torch.randn(n, n, device=device) for _ in range(3))
    if torch.device(device).type == "cuda":
        return lambda: (torch.mm(a, b, out=out), torch.cuda.synchronize())
    return lambda: torch.mm(a, b, out=out)


def _batch(K: int, B: int, obs_dim: int, action_dim: int, device: str = "cpu") -> Batch:
    g = torch.Generator().manual_seed(0)
    b = Batch(torch.randn(B, obs_dim, generator=g), torch.rand(B, action_dim, generator=g) * 2 - 1,
              (torch.rand(B, K, generator=g) < 0.1).float(), torch.randn(B, obs_dim, generator=g), torch.zeros(B))
    return b.to(device)


def _rate(fn, seconds: float) -> float:
    t0, n = time.perf_counter(), 0
    while True:
        fn()
        n += 1
        el = time.perf_counter() - t0
        if el >= seconds:
            return n / el


def alternating_rates(fns: dict[str, Callable[[], object]], seconds: float, rounds: int) -> dict[str, float]:
    """Calls per second of each function, the median over `rounds` alternating rounds that
    spend about `seconds` on each in all (after a warm-up: allocations, first-call dispatch)."""
    for fn in fns.values():
        for _ in range(3):
            fn()
    rates: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(rounds):
        for k, fn in fns.items():
            rates[k].append(_rate(fn, seconds / rounds))
    return {k: statistics.median(r) for k, r in rates.items()}


def measure(K: int, batch: int = 64, seconds: float = 2.0, *, device: str | None = None, obs_dim: int = 8,
            action_dim: int = 2, config: AgentConfig | None = None, reference: bool = True,
            unfused: bool = True, float32: bool = False, limit: bool = False, rounds: int = 5,
            threads: int | None = None) -> dict:
    """Updates per second of `Learner` (and of the per-head-loop reference) at K heads.

    Spends about `seconds` on each learner, split into `rounds` alternating rounds. `threads`
    sets torch's thread count (default: leave it as the caller set it; the command line uses 2).
    `device` overrides `config.device`; every update ends with `.item()` on its metrics, so GPU
    timings include the synchronisation. `unfused`: also time the learner with its critic
    kernel switched off; `float32`: also time a float32 learner (for a reduced `precision`);
    `limit`: also time the matmul limit (`limit_updates_per_s`, and `fraction_of_limit`)."""
    if threads is not None:
        torch.set_num_threads(threads)
    cfg = config or AgentConfig(batch_size=batch)
    if device is not None:
        cfg = dataclasses.replace(cfg, device=device)
    learner = Learner(cfg, obs_dim, action_dim, K, seed=0)
    b = _batch(K, batch, obs_dim, action_dim, cfg.device)
    fns = {"updates_per_s": lambda: learner.update(b)}
    if unfused and kernels.available() and torch.device(cfg.device).type == "cpu":
        def unfused_update():
            with kernels.use_kernels(False):  # the critic's per-head part as plain torch ops
                learner.update(b)
        fns["unfused_updates_per_s"] = unfused_update
    if float32 and learner.precision != "float32":  # the same learner in float32, for the ratio
        learner32 = Learner(dataclasses.replace(cfg, precision="float32"), obs_dim, action_dim, K, seed=0)
        fns["float32_updates_per_s"] = lambda: learner32.update(b)
    if reference:
        ref = ReferenceLearner(cfg, learner.state.actor, learner.state.critic)
        fns["reference_updates_per_s"] = lambda: ref.update(b)
    flops = flops_per_update(K, batch, obs_dim, action_dim, cfg.actor_hidden, cfg.critic_hidden,
                             cfg.critic_form)
    if limit:
        fns["limit_updates_per_s"] = square_matmul(flops, cfg.device)
    rates = alternating_rates(fns, seconds, rounds)
    out: dict = {"K": K, "batch": batch, "device": cfg.device, "precision": learner.precision,
                 "default": learner.precision == resolve_precision("auto", K, cfg.device),
                 "threads": torch.get_num_threads()}
    out.update(rates)
    if not reference:
        out["reference_updates_per_s"] = float("nan")
    out.setdefault("unfused_updates_per_s", float("nan"))
    out.setdefault("float32_updates_per_s", float("nan"))
    out.setdefault("limit_updates_per_s", float("nan"))
    out["fraction_of_limit"] = out["updates_per_s"] / out["limit_updates_per_s"]
    out["speedup"] = out["updates_per_s"] / out["reference_updates_per_s"]
    out["flops_per_update"] = flops
    out["gflops_per_s"] = flops * out["updates_per_s"] / 1e9
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--heads", type=int, nargs="+", default=[1, 18, 43])
    p.add_argument("--batches", type=int, nargs="+", default=[64, 256])
    p.add_argument("--seconds", type=float, default=2.0, help="per learner per configuration")
    p.add_argument("--precision", choices=["auto", "float32", "bfloat16"], default="float32")
    p.add_argument("--no-reference", action="store_true")
    p.add_argument("--threads", type=int, default=THREADS)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} threads; limit: a float32 matmul of the update's FLOPs")
    print(f"{'K':>3} {'batch':>5} {'updates/s':>10} {'unfused':>8} {'reference':>10} {'speedup':>8} "
          f"{'MFLOP/upd':>10} {'GFLOP/s':>8} {'limit':>8} {'% limit':>8}")
    for B in args.batches:
        for K in args.heads:
            cfg = AgentConfig(batch_size=B, precision=args.precision)
            r = measure(K, B, args.seconds, config=cfg, reference=not args.no_reference, limit=True)
            print(f"{K:>3} {B:>5} {r['updates_per_s']:>10.1f} {r['unfused_updates_per_s']:>8.1f} "
                  f"{r['reference_updates_per_s']:>10.1f} "
                  f"{r['speedup']:>7.1f}x {r['flops_per_update'] / 1e6:>10.1f} {r['gflops_per_s']:>8.1f} "
                  f"{r['limit_updates_per_s']:>8.1f} {100 * r['fraction_of_limit']:>7.0f}%", flush=True)


if __name__ == "__main__":
    main()
