"""The agent learns (Brax style: not just that training runs, but that test reward rises).

The 18-task stream of fig3-left follows near(red, blue); the eight fist-direction heads
(north/south/east/west of the fist relative to each block) are never followed, so whatever they
learn they learn off-policy from the intentional head's experience: the paper's mechanism.
They start near their chance level (about 0.5) and, in the paper agent's runs measured while
writing this test, reached 0.96-0.99 within 4,000 steps; the test trains the default agent.
"""

from __future__ import annotations

import numpy as np
import pytest

from iu.agent import AgentConfig
from iu.experiments.run import read_metrics
from iu.experiments.train import TrainConfig, train


from iu.agent.config import native_bf16_matmul

NO_NATIVE_BF16 = pytest.mark.skipif(
    not native_bf16_matmul(),
    reason="this CPU has no bf16 matrix instructions (AMX, AVX512-BF16): bf16 would be emulated, about 4x "
           "slower, and precision 'auto' never picks it here")


@pytest.mark.slow
@pytest.mark.parametrize("precision", ["float32", pytest.param("bfloat16", marks=NO_NATIVE_BF16)])
def test_unintentional_heads_learn_off_policy(tmp_path, precision):
    """Also the learning test that the bfloat16 path must pass unchanged (issue 5)."""
    run = train(
        TrainConfig(
            experiment="fig3-left", tasks=18, steps=4_000, eval_every=4_000, eval_episodes=10,
            eval_episodes_intentional=10, out=str(tmp_path / "run"), threads=1, save_replay=False,
            agent=AgentConfig(replay_size=10_000, precision=precision),
        ),
        progress=False,
    )
    import json

    names = json.loads((run / "config.json").read_text())["task_names"]
    rows = read_metrics(run)
    assert [r["step"] for r in rows] == [0, 4_000]
    directions = [i for i, n in enumerate(names)
                  if n.split("(")[0] in ("north", "south", "east", "west") and "fist" in n]
    assert len(directions) == 8
    before = np.array(rows[0]["test_reward"])[directions]
    after = np.array(rows[-1]["test_reward"])[directions]
    assert before.mean() < 0.7  # the untrained heads are near chance
    assert after.mean() > 0.85, f"fist-direction heads reached only {after.round(2)}"
    assert after.mean() > before.mean() + 0.25
    assert (after > 0.6).all(), f"some fist-direction head did not learn: {after.round(2)}"
