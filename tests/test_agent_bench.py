"""bench.learner_speed: the analytic FLOP count and a smoke run of `measure`."""

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from bench.learner_speed import _batch, flops_per_update, measure, square_matmul
from iu.agent import AgentConfig, Learner, kernels


@pytest.mark.parametrize("K,form", [(1, "preactivation"), (7, "preactivation"), (7, "additive")])
def test_flops_per_update_matches_counted_matmuls(K, form):
    """The layer-size count against torch's FLOP counter over one real update. They differ by the
    bias columns, the output layer's input gradient (an elementwise product in the learner) and
    in-place `addmm_` (additive form), which the counter skips: within 2% (5% additive). The
    counter sees torch ops only, so the critic's fused kernel is switched off here."""
    cfg = AgentConfig(actor_hidden=32, critic_hidden=48, critic_form=form)
    learner = Learner(cfg, 8, 2, K, seed=0)
    batch = _batch(K, 16, 8, 2)
    with FlopCounterMode(display=False) as counter, kernels.use_kernels(False):
        learner.update(batch)
    expected = flops_per_update(K, 16, 8, 2, 32, 48, form)
    assert counter.get_total_flops() == pytest.approx(expected, rel=0.02 if form == "preactivation" else 0.05)


def test_measure_smoke():
    threads = torch.get_num_threads()
    cfg = AgentConfig(actor_hidden=16, critic_hidden=16, batch_size=8)
    r = measure(3, batch=8, seconds=0.2, config=cfg, rounds=2, threads=1, limit=True)
    torch.set_num_threads(threads)
    assert r["updates_per_s"] > 0 and r["reference_updates_per_s"] > 0
    assert r["flops_per_update"] == flops_per_update(3, 8, 8, 2, 16, 16)
    assert r["limit_updates_per_s"] > 0
    assert r["fraction_of_limit"] == r["updates_per_s"] / r["limit_updates_per_s"]


def test_square_matmul_has_the_update_flops():
    """The limit's matmul: 2 n^3 within rounding of the update's FLOPs (n rounded to an integer)."""
    flops = flops_per_update(43, 64)
    out = square_matmul(flops)()
    n = out.shape[0]
    assert out.shape == (n, n) and abs(2 * n**3 - flops) <= 2 * ((n + 0.5) ** 3 - n**3)


def test_measure_bfloat16_against_float32_smoke():
    threads = torch.get_num_threads()
    cfg = AgentConfig(actor_hidden=16, critic_hidden=16, batch_size=8, precision="bfloat16")
    r = measure(3, batch=8, seconds=0.2, config=cfg, rounds=2, threads=1, reference=False,
                unfused=False, float32=True)
    torch.set_num_threads(threads)
    assert r["precision"] == "bfloat16" and r["updates_per_s"] > 0 and r["float32_updates_per_s"] > 0


def test_importing_iu_makes_openmp_threads_wait_passively_unless_the_user_chose():
    """The thread policy that `python -m bench.threads` measured is never the slow case: it is
    set by `import iu` (before torch loads), and a user's own setting wins."""
    import os
    import subprocess
    import sys

    code = "import os, iu; print(os.environ['OMP_WAIT_POLICY'])"
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    assert subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True).stdout.strip() == "PASSIVE"
    env["OMP_WAIT_POLICY"] = "ACTIVE"
    assert subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True).stdout.strip() == "ACTIVE"


def test_thread_benchmark_records_the_cpu():
    from bench.threads import POLICIES, cpu_facts

    facts = cpu_facts()
    assert set(facts) == {"cpu", "cores", "instructions"} and facts["cores"] >= 1
    assert set(facts["instructions"]) <= {"avx2", "fma", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile"}
    assert "iu's default: 2 threads" in POLICIES


def test_masked_speed_smoke():
    """bench.masked_speed times the learner with the playroom's task masks against the same
    learner without them (fig5-left's 7 tasks: 7 distinct masks)."""
    from bench.masked_speed import measure as measure_masked

    r = measure_masked("fig5-left", 7, batch=8, seconds=0.2, rounds=2)
    assert r["masks"] == 7 and r["masked_updates_per_s"] > 0 and r["unmasked_updates_per_s"] > 0
    r = measure_masked("fig5-left", 7, batch=8, seconds=0.2, rounds=2, preact_l2=0.01)
    assert r["preact_l2"] == 0.01 and r["masked_updates_per_s"] > 0
