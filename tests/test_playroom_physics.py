"""The playroom's physics: the border, the walls, the pad, pushing, resting blocks."""

from __future__ import annotations

import numpy as np
import pytest

import iu  # noqa: F401
from iu.playroom import PlayroomEnv

TOL = 0.005   # soft contacts let a block sink into the border by well under a millimetre


def drive(env, target_of, steps):
    """Step with the fist heading for `target_of(env)` (an xy) at full speed."""
    for _ in range(steps):
        d = np.asarray(target_of(env)) - env.positions()["fist"]
        n = np.linalg.norm(d)
        env.step((d / n if n > 1e-9 else np.zeros(2)).astype(np.float32))


@pytest.mark.parametrize("scale", [1.0, 1.5])
@pytest.mark.parametrize("corner", [(1, 1), (-1, -1), (1, -1)])
def test_border_stops_blocks_at_the_corner(scale, corner):
    env = PlayroomEnv(blocks=2, scale=scale)
    c = env.config
    sx, sy = corner
    # Red in the middle, the fist behind it (opposite the corner), blue out of the way.
    env.reset(seed=0, options={"red": (0.0, 0.0), "fist": (-0.15 * sx, -0.15 * sy),
                               "blue": (-0.2 * sx, 0.2 * sy)})
    # Aim a little past the block's centre toward the corner so the push keeps going there.
    push = lambda e: e.positions()["red"] + 0.05 * np.array(corner)  # noqa: E731
    drive(env, push, int(60 * scale))
    red = env.positions()["red"]
    assert np.all(np.abs(red) <= c.block_limit + TOL), red
    assert np.all(np.abs(red) >= c.block_limit - 0.02), red     # it did get to the corner
    # Keep shoving: the border holds.
    for _ in range(20):
        env.step(np.array(corner, np.float32))
    assert np.all(np.abs(env.positions()["red"]) <= c.block_limit + TOL)


@pytest.mark.parametrize("scale", [1.0, 1.5])
def test_fist_reaches_every_corner(scale):
    env = PlayroomEnv(blocks=3, pad=True, scale=scale)
    c = env.config
    env.reset(seed=0, options={"red": (0.0, 0.2), "blue": (0.2, 0.0), "green": (-0.2, 0.0),
                               "fist": (0.0, 0.0)})
    # Along a diagonal to the north-west corner, then round the arena through the slot
    # between the border and the outer walls.
    for corner in [(-1, 1), (1, 1), (1, -1), (-1, -1)]:
        for _ in range(int(40 * scale)):
            env.step(np.array(corner, np.float32))
        fist = env.positions()["fist"]
        assert np.all(np.abs(fist) >= c.half_side - c.fist_radius - TOL), (corner, fist)
        assert np.all(np.abs(fist) <= c.half_side - c.fist_radius + TOL), (corner, fist)
        assert np.all(np.abs(fist) > c.block_limit + 0.06)   # beyond the border


def test_fist_passes_through_the_border_behind_a_block():
    env = PlayroomEnv(blocks=2)
    c = env.config
    lim = c.block_limit
    # Red against the east border; the fist runs north through the slot behind it.
    env.reset(seed=0, options={"red": (lim, 0.0), "blue": (-0.2, 0.2),
                               "fist": (c.half_side - 0.055, -0.3)})
    for _ in range(30):
        env.step(np.array([0.0, 1.0], np.float32))
    assert env.positions()["fist"][1] > 0.25
    np.testing.assert_allclose(env.positions()["red"], [lim, 0.0], atol=TOL)


def test_pad_touches_nothing():
    env = PlayroomEnv(blocks=3, pad=True)
    nopad = PlayroomEnv(blocks=3, pad=False)
    px, py = env.config.pad_xy
    layout = {"red": (px - 0.2, py), "fist": (px - 0.33, py), "blue": (-0.2, -0.2),
              "green": (0.2, -0.2)}
    for e in (env, nopad):
        e.reset(seed=0, options=layout)
    crossed = False
    for _ in range(30):
        for e in (env, nopad):
            e.step(np.array([1.0, 0.0], np.float32))
        assert not any("pad" in g1 or "pad" in g2 for g1, g2 in env.scene.contacts())
        # The same trajectory as a scene without a pad, to the last bit.
        assert np.array_equal(env.data.qpos, nopad.data.qpos)
        crossed |= abs(env.positions()["red"][0] - px) < 0.02
        crossed |= abs(env.positions()["fist"][0] - px) < 0.02
    assert crossed
    # A block resting on the pad sits at the same height as one on bare floor.
    env.reset(seed=0, options={"red": (px, py), "blue": (-0.2, -0.2), "green": (0.2, -0.2),
                               "fist": (-0.3, 0.3)})
    for _ in range(20):
        env.step(np.zeros(2, np.float32))
    assert env.scene.block_z("red") == pytest.approx(env.scene.block_z("blue"), abs=1e-9)
    assert not any("pad" in g1 or "pad" in g2 for g1, g2 in env.scene.contacts())


def test_pad_geom_has_no_collision_bits():
    env = PlayroomEnv(blocks=2, pad=True)
    pad = env.scene.geom_names.index("pad")
    assert env.model.geom_contype[pad] == 0 and env.model.geom_conaffinity[pad] == 0


def test_blocks_at_rest_stay_at_rest():
    env = PlayroomEnv(blocks=3, pad=True)
    env.reset(seed=0, options={"red": (-0.2, -0.2), "blue": (0.0, 0.1), "green": (0.2, -0.1),
                               "fist": (-0.33, 0.33)})
    start = env.positions()
    for _ in range(60):
        env.step(np.zeros(2, np.float32))
    end = env.positions()
    for name in ("red", "blue", "green", "fist"):
        np.testing.assert_allclose(end[name], start[name], atol=1e-6)
    for colour in ("red", "blue", "green"):
        assert np.linalg.norm(env.scene.block_velocity(colour)) < 1e-6
        assert env.scene.block_z(colour) == pytest.approx(0.06, abs=2e-3)


def test_fist_pushes_a_block():
    env = PlayroomEnv(blocks=2)
    env.reset(seed=0, options={"red": (-0.05, 0.0), "fist": (-0.2, 0.0), "blue": (0.0, 0.2)})
    for _ in range(10):
        env.step(np.array([1.0, 0.0], np.float32))
    red = env.positions()["red"]
    assert red[0] > 0.08                     # pushed over 13 cm in 0.5 s
    assert abs(red[1]) < 0.02
    # It moves with the fist, close to full speed, and stays upright.
    assert env.positions()["fist"][0] > 0.0
    assert env.scene.block_z("red") == pytest.approx(0.06, abs=0.01)


def test_fist_moves_at_max_speed_and_stops():
    env = PlayroomEnv(blocks=2)
    env.reset(seed=0, options={"red": (0.2, 0.2), "blue": (0.2, -0.2), "fist": (-0.3, 0.0)})
    env.step(np.array([1.0, 0.0], np.float32))
    np.testing.assert_allclose(env.scene.fist_velocity(), [0.5, 0.0], atol=1e-6)
    x0 = env.positions()["fist"][0]
    env.step(np.array([1.0, 0.0], np.float32))
    assert env.positions()["fist"][0] - x0 == pytest.approx(0.5 * 0.05, rel=1e-6)
    env.step(np.zeros(2, np.float32))
    np.testing.assert_allclose(env.scene.fist_velocity(), [0.0, 0.0], atol=1e-6)


def test_fist_can_push_three_blocks():
    env = PlayroomEnv(blocks=3, pad=True)
    env.reset(seed=0, options={"red": (-0.2, 0.0), "blue": (-0.08, 0.0), "green": (0.04, 0.0),
                               "fist": (-0.32, 0.0)})
    for _ in range(10):
        env.step(np.array([1.0, 0.0], np.float32))
    assert env.positions()["green"][0] > 0.04 + 0.12       # over 0.24 m/s with three in a row


@pytest.mark.parametrize("shape", ["sphere", "cylinder"])
def test_other_shapes_are_pushed_and_bounded(shape):
    env = PlayroomEnv(blocks=2, shape=shape)
    c = env.config
    env.reset(seed=0, options={"red": (0.0, 0.0), "fist": (-0.15, -0.15), "blue": (-0.2, 0.2)})
    drive(env, lambda e: e.positions()["red"] + 0.05, 60)
    red = env.positions()["red"]
    assert np.all(np.abs(red) <= c.block_limit + TOL)
    assert red[0] > 0.1 and red[1] > 0.1
