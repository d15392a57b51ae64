"""Videos and film strips of one head acting greedily (the paper's figure 6)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from iu.experiments.evaluate import head_policy
from iu.experiments.run import LoadedRun

# Colours of the trajectories, matched to the blocks' names.
_LINE_COLOURS = {"fist": "black", "pad": "orange"}


def rollout(run: LoadedRun, head: int, seed: int, camera: str = "top", render: bool = True,
            compose: int | None = None):
    """One greedy episode of `head` (with `compose`, played composed): its frames, the xy
    trajectory of every object, its rewards, the environment and the acting head at each step."""
    act = head_policy(run.learner, compose)
    env = run.make_env()
    env.render_mode = "rgb_array"
    obs, _ = env.reset(seed=seed)
    frames, rewards, acting = [], [], []
    positions = {name: [xy.copy()] for name, xy in env.positions().items()}
    if render:
        frames.append(env.render_camera(camera))
    for _ in range(env.config.episode_steps):
        action = act(obs[None], np.array([head]))[0]
        acting.append(head if compose is None else int(act.chosen[0]))
        obs, _, _, _, info = env.step(action)
        rewards.append(float(info["rewards"][head]))
        for name, xy in env.positions().items():
            positions[name].append(xy.copy())
        if render:
            frames.append(env.render_camera(camera))
    env.close()
    return frames, {k: np.array(v) for k, v in positions.items()}, np.array(rewards), env, acting


def env_rollout(run: LoadedRun, head: int, seed: int, compose: int | None = None) -> tuple[list[np.ndarray], int]:
    """One greedy episode of `head` (with `compose`, played composed) in an --env run's
    environment, rendered as rgb_array: its frames and the env's frame rate."""
    from iu.experiments.train import make_env_factory

    act = head_policy(run.learner, compose)
    env = make_env_factory(run.config, render_mode="rgb_array")()
    obs, _ = env.reset(seed=seed)
    frames = [env.render()]
    if not isinstance(frames[0], np.ndarray):
        env.close()
        raise ValueError(f"--env {run.config.env} does not render rgb_array frames (render() gave "
                         f"{type(frames[0]).__name__})")
    for _ in range(env.episode_steps):
        obs, _, terminated, truncated, _ = env.step(act(obs[None], np.array([head]))[0])
        frames.append(env.render())
        if terminated or truncated:
            break
    fps = float(env.env.metadata.get("render_fps") or 30)
    env.close()
    return frames, fps


def write_video(run: LoadedRun, task: str, out: str | Path, seed: int = 0, camera: str = "angled",
                fps: float | None = None, compose: int | None = None) -> Path:
    """An MP4 of the head of `task` acting greedily for one episode (with `compose`: the heads
    composed by its critic, a choice every `compose` steps)."""
    import imageio.v2 as imageio

    head = run.head_index(task)
    if run.config.env is not None:
        frames, fps_env = env_rollout(run, head, seed, compose)
        fps = fps or fps_env
    else:
        frames, _, rewards, env, _ = rollout(run, head, seed, camera, compose=compose)
        fps = fps or env.metadata["render_fps"]  # real time (imageio takes a fractional rate)
    out = _checked_out(out, ".mp4")
    tmp = out.with_name(f".{out.stem}.partial.mp4")
    with imageio.get_writer(tmp, fps=fps, codec="libx264", quality=7, macro_block_size=8) as writer:
        for frame in frames:
            writer.append_data(frame)
    tmp.replace(out)
    return out


def write_strip(run: LoadedRun, task: str, out: str | Path, seed: int = 0, frames_shown: int = 8,
                camera: str = "top", compose: int | None = None) -> Path:
    """A PNG film strip of the episode with the xy trajectories of fist and blocks under it
    (with `compose`: played composed, each frame titled with the head acting then)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    head = run.head_index(task)
    if run.config.env is not None:
        raise ValueError("--strip draws the playroom's object trajectories; for an --env run write the "
                         "video (without --strip)")
    frames, positions, rewards, env, acting = rollout(run, head, seed, camera, compose=compose)
    out = _checked_out(out, ".png")
    picks = np.linspace(0, len(frames) - 1, frames_shown).round().astype(int)
    fig = plt.figure(figsize=(2.0 * frames_shown, 5.2))
    grid = fig.add_gridspec(2, frames_shown, height_ratios=[1, 1.4])
    for col, index in enumerate(picks):
        ax = fig.add_subplot(grid[0, col])
        ax.imshow(frames[index])
        title = f"t = {index * env.config.control_dt:.1f} s"
        if compose is not None:  # the head acting in the step that follows the frame
            title += f"\n{run.task_names[acting[min(index, len(acting) - 1)]]}"
        ax.set_title(title, fontsize=6 if compose is not None else 8)
        ax.axis("off")
    ax = fig.add_subplot(grid[1, frames_shown // 4: frames_shown - frames_shown // 4])
    half = env.config.arena_side / 2
    for name, xy in positions.items():
        colour = _LINE_COLOURS.get(name, name)
        if name == "pad":
            ax.add_patch(plt.Circle(xy[0], env.config.pad_radius, color=colour, alpha=0.35))
            continue
        ax.plot(xy[:, 0], xy[:, 1], color=colour, lw=1.5, label=name)
        ax.plot(*xy[0], "o", color=colour, ms=4)
        ax.plot(*xy[-1], "s", color=colour, ms=5)
    ax.set_xlim(-half, half)
    ax.set_ylim(-half, half)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, east)")
    ax.set_ylabel("y (m, north)")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    played = "" if compose is None else f", composed by its critic every {compose} steps"
    fig.suptitle(f"{run.task_names[head]}{played}: mean reward {rewards.mean():.2f} (step {run.step})")
    tmp = out.with_name(f".{out.stem}.partial.png")
    fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")
    plt.close(fig)
    tmp.replace(out)
    return out


def _checked_out(out: str | Path, suffix: str) -> Path:
    out = Path(out)
    if out.suffix.lower() != suffix:
        raise ValueError(f"output file {out} should end in {suffix}")
    out.parent.mkdir(parents=True, exist_ok=True)
    return out
