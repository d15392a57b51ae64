"""Environment step against raw physics, in one run: what the env adds to `mj_step`.

`PlayroomEnv(blocks=3, pad=True)` (43 tasks) steps with random actions; the raw side calls
`mujoco.mj_step(model, data, nstep=n_substeps)` on the same model, from the same start state
with the same (clipped, scaled) controls, so both sides simulate the identical trajectory and
the difference is the env's own cost: action checks, observation, 43 rewards, info. The two
sides alternate episode by episode (order swapped each round) so machine noise cancels.
Target: ratio = env time / raw time <= 1.3.

    python -m bench.env_speed [--seconds 6]
"""

from __future__ import annotations

import argparse
import time

import mujoco
import numpy as np

EPISODE = 200


def measure(seconds: float = 6.0, blocks: int = 3, pad: bool = True, seed: int = 0) -> dict:
    """Control steps per second of the env and of raw physics, and their ratio (>= 1 slower)."""
    import iu  # noqa: F401  (MUJOCO_GL, registration)
    from iu.playroom import PlayroomEnv

    env = PlayroomEnv(blocks=blocks, pad=pad)
    model, data = env.model, env.data
    raw = mujoco.MjData(model)
    nsub = env.config.n_substeps
    rng = np.random.default_rng(seed)
    env_time = raw_time = 0.0
    steps = 0
    rounds = 0
    step = env.step                  # what a fast caller does: env.unwrapped.step
    mj_step = mujoco.mj_step
    ctrl = raw.ctrl
    while env_time + raw_time < seconds or rounds < 2:
        actions = rng.uniform(-1.0, 1.0, size=(EPISODE, 2)).astype(np.float32)
        controls = np.clip(actions.astype(np.float64), -1, 1) * env.config.max_speed
        env.reset(seed=seed + rounds)
        mujoco.mj_copyData(raw, model, data)

        def run_env():
            t = time.perf_counter()
            for a in actions:
                step(a)
            return time.perf_counter() - t

        def run_raw():
            t = time.perf_counter()
            for c in controls:
                ctrl[:] = c
                mj_step(model, raw, nstep=nsub)
            return time.perf_counter() - t

        if rounds % 2:
            raw_time += run_raw()
            env_time += run_env()
        else:
            env_time += run_env()
            raw_time += run_raw()
        steps += EPISODE
        rounds += 1
    same = bool(np.array_equal(raw.qpos, data.qpos))  # the two sides simulated the same thing
    env_rate, raw_rate = steps / env_time, steps / raw_time
    return {
        "steps_per_s": env_rate,
        "raw_physics_steps_per_s": raw_rate,
        "ratio": raw_rate / env_rate,
        "overhead_us": 1e6 * (env_time - raw_time) / steps,
        "tasks": len(env.tasks),
        "substeps": nsub,
        "steps": steps,
        "same_trajectory": same,
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=6.0, help="total timed seconds")
    args = parser.parse_args(argv)
    r = measure(args.seconds)
    print(f"env step ({r['tasks']} tasks): {r['steps_per_s']:9.0f} control steps/s")
    print(f"raw mj_step (nstep={r['substeps']}): "
          f"{r['raw_physics_steps_per_s']:9.0f} control steps/s")
    print(f"ratio (env time / raw time): {r['ratio']:.3f}   (target <= 1.3; "
          f"env adds {r['overhead_us']:.1f} us a step; same trajectory: {r['same_trajectory']})")


if __name__ == "__main__":
    main()
