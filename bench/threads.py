"""Thread policies of the learner, on an idle machine and beside one competing busy process.

    python -m bench.threads [--heads 18] [--batch 64] [--seconds 4] [--rounds 3] [--out FILE]

Each policy trains the learner in its own process (OpenMP reads its environment once, at
start) for `--seconds`, alternating policies round by round, once with nothing else running and
once beside a competitor (a second process running the same update on one thread, as a
background training run does). A policy's figure is the median of its rounds; the ratio of the
best policy to each, per condition, is what to compare (target: iu's default within 1.2x of the
best when idle and 2x with the competitor). The CPU model and its instruction sets are recorded.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

POLICIES = {
    "iu's default: 2 threads": {"threads": 2, "env": {"OMP_WAIT_POLICY": None}},
    "1 thread": {"threads": 1, "env": {"OMP_WAIT_POLICY": None}},
    "2 threads, OpenMP spinning": {"threads": 2, "env": {"OMP_WAIT_POLICY": "ACTIVE"}},
}
"""Each policy's thread count and the environment it starts with (None: unset, so that what
importing `iu` sets applies)."""

WORKER = r"""
import iu  # first, as the `iu` command does: its OpenMP settings apply before torch loads
import sys, time, torch
threads, heads, batch, seconds = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4])
torch.set_num_threads(threads)
from iu.agent import AgentConfig, Learner
from iu.agent.replay import Batch
learner = Learner(AgentConfig(batch_size=batch, precision="float32"), 4, 2, heads)
g = torch.Generator().manual_seed(0)
b = Batch(torch.randn(batch, 4, generator=g), torch.rand(batch, 2, generator=g) * 2 - 1,
          torch.rand(batch, heads, generator=g), torch.randn(batch, 4, generator=g), torch.zeros(batch))
for _ in range(5):
    learner.update(b)
n, start = 0, time.perf_counter()
while time.perf_counter() - start < seconds:
    learner.update(b)
    n += 1
print(n / (time.perf_counter() - start))
"""


def cpu_facts() -> dict:
    """The CPU's model name and the instruction-set flags that matter to the learner's speed."""
    model, flags = "", set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and not model:
                model = line.split(":", 1)[1].strip()
            if line.startswith("flags") and not flags:
                flags = set(line.split(":", 1)[1].split())
    except OSError:
        pass
    wanted = ("avx2", "fma", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")
    return {"cpu": model, "cores": os.cpu_count(), "instructions": [f for f in wanted if f in flags]}


def _worker(threads: int, env: dict, heads: int, batch: int, seconds: float) -> subprocess.Popen:
    full = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    for key, value in env.items():
        if value is None:
            full.pop(key, None)
        else:
            full[key] = value
    return subprocess.Popen([sys.executable, "-c", WORKER, str(threads), str(heads), str(batch), str(seconds)],
                            env=full, stdout=subprocess.PIPE, text=True)


def measure(heads: int = 18, batch: int = 64, seconds: float = 4.0, rounds: int = 3) -> dict:
    results = {name: {"idle": [], "competed": []} for name in POLICIES}
    for _ in range(rounds):
        for condition in ("idle", "competed"):
            for name, policy in POLICIES.items():
                competitor = None
                if condition == "competed":  # one busy process that outlives the measurement
                    competitor = _worker(1, {"OMP_WAIT_POLICY": None}, heads, batch, seconds + 8.0)
                    time.sleep(2.0)  # let it reach its update loop
                worker = _worker(policy["threads"], policy["env"], heads, batch, seconds)
                out, _ = worker.communicate()
                if competitor is not None:
                    competitor.kill()
                    competitor.wait()
                results[name][condition].append(float(out.strip().splitlines()[-1]))
    table = {}
    for condition in ("idle", "competed"):
        medians = {name: statistics.median(r[condition]) for name, r in results.items()}
        best = max(medians.values())
        table[condition] = {name: {"updates_per_s": m, "slowdown_vs_best": best / m, "rounds": results[name][condition]}
                            for name, m in medians.items()}
    return {"machine": cpu_facts(), "heads": heads, "batch": batch, "seconds": seconds, "rounds": rounds,
            "date": time.strftime("%Y-%m-%d %H:%M:%S"), "policies": table}


def main() -> None:
    p = argparse.ArgumentParser(prog="python -m bench.threads", description=__doc__.split("\n\n")[0])
    p.add_argument("--heads", type=int, default=18)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--seconds", type=float, default=4.0)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--out", type=Path, help="write the results as JSON here")
    args = p.parse_args()
    r = measure(args.heads, args.batch, args.seconds, args.rounds)
    print(f"{r['machine']['cpu']} ({', '.join(r['machine']['instructions'])}), K = {args.heads}, batch {args.batch}")
    for condition, rows in r["policies"].items():
        for name, row in rows.items():
            print(f"  {condition:9s} {name:42s} {row['updates_per_s']:7.1f} updates/s  "
                  f"{row['slowdown_vs_best']:5.2f}x the best")
    if args.out:
        args.out.write_text(json.dumps(r, indent=2) + "\n")
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
