"""The benchmark suite: one command, one table, one JSON file.

    python -m bench [--quick] [--out bench/results.json] [--skip sb3,eval]

Every figure is a ratio measured in this run against its reference on the same machine and
threads (these machines are shared and noisy, so absolute numbers from different runs are not
comparable):
- learner updates/s for K in {1, 18, 43} at batch 64 and 256, against the per-head-loop reference
  and against the machine's own limit (the update's FLOPs at the sustained rate of one plain
  float32 matmul of the same total FLOPs, timed in the same alternating rounds as the learner);
  the same with `precision="bfloat16"` (the actor's layer-3 products on bf16 copies), against
  the same float32 limit; each row says whether its precision is the one that the default
  (`precision="auto"`) resolves to on this machine for that K;
- the learner with per-head input masks (`--head-inputs task`, fig5-left's 7 and 43 tasks)
  against the same autograd learner without masks;
- end-to-end training steps/s at K = 1 against Stable-Baselines3's DDPG (optional extra `bench`);
- evaluating 43 heads x 10 episodes batched against 430 sequential episodes;
- the environment step against the raw MuJoCo physics it contains;
- the learner's thread policies, idle and beside a competing process (`bench.threads`).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import torch

TARGETS = {
    "learner_k43_b64_updates_per_s": 150.0,
    "learner_k43_b64_fraction_of_limit": 0.5,
    "train_vs_sb3_ratio": 2.0,
    "eval_ratio": 10.0,
    "env_ratio_max": 1.3,
}


def machine() -> dict:
    from bench.threads import cpu_facts

    facts = cpu_facts()
    return {
        "cpu": facts["cpu"] or platform.processor(), "instructions": facts["instructions"],
        "cores": os.cpu_count(), "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__, "python": platform.python_version(),
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
    }


def run(quick: bool, skip: set[str], device: str) -> dict:
    from bench import env_speed, eval_speed, learner_speed, train_vs_sb3
    from iu.agent import AgentConfig

    seconds = 1.0 if quick else 3.0
    results: dict = {"machine": machine(), "targets": TARGETS}
    results["learner"] = []
    for precision in ("float32", "bfloat16"):
        bf16 = precision == "bfloat16"
        for k in (1, 18, 43):
            for batch in (64, 256):
                cfg = AgentConfig(batch_size=batch, device=device, precision=precision)
                # The bf16 rows: the learner alone (its references are the float32 rows').
                row = learner_speed.measure(k, batch, seconds, config=cfg, reference=not bf16,
                                            unfused=not bf16, float32=bf16, limit=True)
                limit = row["limit_updates_per_s"]
                results["learner"].append(row)
                against = (f"float32 {row['float32_updates_per_s']:6.1f}" if bf16 else
                           f"unfused {row['unfused_updates_per_s']:6.1f}, reference "
                           f"{row['reference_updates_per_s']:6.1f}")
                print(f"learner {precision} K={k:2d} batch={batch:3d}: {row['updates_per_s']:7.1f} "
                      f"updates/s  ({against}, float32 limit {limit:7.1f}, "
                      f"{100 * row['fraction_of_limit']:4.1f}% of it){'  [the default here]' if row['default'] else ''}",
                      flush=True)
    if "masked" not in skip:
        from bench import masked_speed

        results["masked"] = [masked_speed.measure("fig5-left", k, 64, 2 * seconds) for k in (7, 43)]
        for r in results["masked"]:
            print(f"learner with task masks, fig5-left K={r['K']} ({r['masks']} masks): "
                  f"{r['masked_updates_per_s']:.1f} updates/s, {r['ratio']:.2f}x the unmasked autograd learner's",
                  flush=True)
    if "sb3" not in skip:
        try:
            results["train_vs_sb3"] = train_vs_sb3.measure(1000 if quick else 3000, 1 if quick else 3)
            r = results["train_vs_sb3"]
            print(f"train K=1: iu {r['iu_steps_per_s']:.0f} steps/s, SB3 {r['sb3_steps_per_s']:.0f} "
                  f"steps/s, ratio {r['ratio']:.2f}", flush=True)
        except ImportError as exc:
            print(f"train_vs_sb3 skipped: {exc} (pip install -e '.[bench]')")
    if "eval" not in skip:
        results["eval"] = eval_speed.measure(2 if quick else 10)
        r = results["eval"]
        print(f"eval {r['heads']} heads x {r['episodes']}: batched ({r['threads']} threads) {r['batched_s']:.1f} s, "
              f"sequential {r['sequential_s']:.1f} s, ratio {r['ratio']:.1f}", flush=True)
    if "threads" not in skip:
        from bench import threads

        results["threads"] = threads.measure(seconds=2.0 if quick else 4.0, rounds=1 if quick else 3)
        for condition, rows in results["threads"]["policies"].items():
            row = rows["iu's default: 2 threads"]
            print(f"threads, {condition}: iu's default {row['updates_per_s']:.1f} updates/s, "
                  f"{row['slowdown_vs_best']:.2f}x the best policy", flush=True)
    if "env" not in skip:
        results["env"] = env_speed.measure(seconds=seconds)
        r = results["env"]
        print(f"env: {r['steps_per_s']:.0f} steps/s, raw physics {r['raw_physics_steps_per_s']:.0f} "
              f"steps/s, ratio {r['ratio']:.3f}", flush=True)
    return results


def main() -> None:
    parser = argparse.ArgumentParser(prog="python -m bench", description="Run iu's benchmark suite.")
    parser.add_argument("--quick", action="store_true", help="shorter measurements (noisier)")
    parser.add_argument("--out", default=str(Path(__file__).with_name("results.json")),
                        help="where to write the JSON results (default bench/results.json)")
    parser.add_argument("--skip", default="", help="comma-separated parts to skip: masked, sb3, eval, env, threads")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    parser.add_argument("--device", default="cpu", help="device of the learner benchmark (cpu or cuda)")
    args = parser.parse_args()
    from iu.agent.config import device_problem

    problem = device_problem(args.device)
    if problem:
        parser.error(f"--device: {problem}")
    torch.set_num_threads(args.threads)
    results = run(args.quick, {s.strip() for s in args.skip.split(",") if s.strip()}, args.device)
    out = Path(args.out)
    tmp = out.with_name(f".{out.name}.partial")
    tmp.write_text(json.dumps(results, indent=2) + "\n")
    tmp.replace(out)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
