"""Smoke test of bench/env_speed.py (the ratio itself is measured by the benchmark suite)."""

import importlib.util
from pathlib import Path

import iu  # noqa: F401

BENCH = Path(__file__).resolve().parents[1] / "bench" / "env_speed.py"


def test_env_speed_measure_runs():
    spec = importlib.util.spec_from_file_location("env_speed", BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    r = module.measure(seconds=0.2)
    assert {"steps_per_s", "raw_physics_steps_per_s", "ratio"} <= set(r)
    assert r["steps_per_s"] > 0 and r["raw_physics_steps_per_s"] > 0
    assert r["tasks"] == 43 and r["substeps"] == 5
    assert r["same_trajectory"]        # both sides simulated the same thing
