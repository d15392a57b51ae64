"""The `--device cuda` path (issue 5): the learner, the training loop and the benchmark on a GPU.

Skipped where torch sees no CUDA device (CI and the CPU machines); on a GPU machine run
`python -m pytest tests/test_cuda.py`. On a GPU the learner has no C kernels: its per-head
parts and Adam are torch ops, the path that `kernels.use_kernels(False)` takes on the CPU
(tests/test_agent.py holds that path equal to the per-head reference), so here the GPU's
updates are held equal to the CPU's.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from iu.agent import AgentConfig, Batch, Learner

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")

OBS, ACT = 8, 2


def _batch(B: int, K: int, seed: int, device: str = "cpu") -> Batch:
    g = torch.Generator().manual_seed(seed)
    b = Batch(torch.randn(B, OBS, generator=g), torch.rand(B, ACT, generator=g) * 2 - 1,
              torch.rand(B, K, generator=g), torch.randn(B, OBS, generator=g),
              (torch.rand(B, generator=g) < 0.1).float())
    return b.to(device)


@pytest.mark.parametrize("form", ["preactivation", "additive"])
def test_cuda_updates_equal_cpu_updates(form):
    cfg = AgentConfig(actor_hidden=32, critic_hidden=48, critic_form=form, tau=0.05, precision="float32")
    cpu = Learner(cfg, OBS, ACT, 5, seed=3)
    gpu = Learner(dataclasses.replace(cfg, device="cuda"), OBS, ACT, 5, seed=3)
    for step in range(4):
        m = cpu.update(_batch(16, 5, step))
        mg = gpu.update(_batch(16, 5, step, "cuda"))
        assert mg["critic_loss"] == pytest.approx(m["critic_loss"], rel=1e-4)
        assert mg["actor_loss"] == pytest.approx(m["actor_loss"], rel=1e-4, abs=1e-6)
    for name in ("actor", "critic", "target_actor", "target_critic"):
        for (n, p), q in zip(getattr(cpu.state, name).named_parameters(),
                             getattr(gpu.state, name).parameters()):
            assert q.device.type == "cuda"
            torch.testing.assert_close(q.cpu(), p, rtol=1e-4, atol=1e-5, msg=f"{name}.{n}")
    assert gpu.update(_batch(16, 5, 9, "cuda"), as_tensors=True)["critic_loss"].device.type == "cuda"


@pytest.mark.parametrize("precision", ["float32", "bfloat16"])
def test_each_head_learns_its_own_reward_on_cuda(precision):
    """tests/test_agent.py's test of the same name, on the GPU: only task j is rewarded."""
    K, j = 4, 2
    cfg = AgentConfig(actor_hidden=32, critic_hidden=48, critic_l2=0.0, gamma=0.5,
                      precision=precision, device="cuda")
    learner = Learner(cfg, OBS, ACT, K, seed=0)
    g = torch.Generator().manual_seed(7)
    obs = torch.randn(64, OBS, generator=g)
    rewards = torch.zeros(64, K)
    rewards[:, j] = 1.0
    for _ in range(150):
        idx = torch.randint(0, 64, (32,), generator=g)
        b = Batch(obs[idx], torch.rand(32, ACT, generator=g) * 2 - 1, rewards[idx],
                  obs[idx].roll(1, 0), torch.zeros(32))
        learner.update(b.to("cuda"))
    q = learner.q_values(obs.numpy()).mean(axis=0)
    assert q[j] > 0.8  # true value 1 / (1 - 0.5) = 2
    assert np.abs(np.delete(q, j)).max() < 0.1


def test_training_on_cuda_runs_and_resumes(tmp_path):
    from iu.experiments.run import load_run, read_metrics
    from iu.experiments.train import TrainConfig, train

    def config(steps: int) -> TrainConfig:
        return TrainConfig(experiment="fig3-left", tasks=6, steps=steps, out=str(tmp_path / "run"),
                           eval_every=400, eval_episodes=1, eval_episodes_intentional=2, threads=1,
                           agent=AgentConfig(warmup=100, replay_size=5_000, device="cuda"))

    run = train(config(400), progress=False)
    assert json.loads((run / "config.json").read_text())["agent"]["device"] == "cuda"
    train(config(800), resume=True, progress=False)
    rows = read_metrics(run)
    assert [r["step"] for r in rows] == [0, 400, 800]
    assert all(np.isfinite(r["critic_loss"]) for r in rows[1:])
    loaded = load_run(run)
    assert next(loaded.learner.state.actor.parameters()).device.type == "cuda"


def test_the_learner_benchmark_runs_on_cuda():
    from bench.learner_speed import measure

    cfg = AgentConfig(actor_hidden=16, critic_hidden=16, batch_size=8)
    r = measure(3, batch=8, seconds=0.2, config=cfg, device="cuda", rounds=2, reference=False,
                limit=True)
    assert r["device"] == "cuda" and r["updates_per_s"] > 0 and r["limit_updates_per_s"] > 0
