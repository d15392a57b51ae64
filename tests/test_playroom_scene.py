"""SceneConfig and the MJCF built from it."""

from __future__ import annotations

import iu  # noqa: F401, I001  (first: it picks MuJoCo's headless GL backend)
import mujoco
import numpy as np
import pytest

from iu.playroom import BlockConfig, PlayroomEnv, Scene, SceneConfig, build_mjcf


def collide(model, g1, g2) -> bool:
    """MuJoCo's contype/conaffinity rule for two geoms."""
    a, b = model.geom(g1), model.geom(g2)
    return bool((a.contype & b.conaffinity) or (b.contype & a.conaffinity))


def test_defaults_follow_spec():
    c = SceneConfig()
    assert c.colours == ("red", "blue") and not c.pad
    b = c.blocks[0]
    assert (b.size, b.shape, b.friction, b.density) == (0.12, "box", 1.0, 600.0)
    assert c.side == pytest.approx(0.8) and c.border_margin == 0.17
    assert c.block_limit == pytest.approx(0.23)
    assert c.pad_radius == 0.10 and c.fist_radius == 0.05 and c.max_speed == 0.5
    assert c.control_step == 0.05 and c.n_substeps == 5 and c.episode_steps == 200
    assert c.observation == "relative"
    assert c.arena_side == c.side and c.control_dt == c.control_step
    assert SceneConfig.make(3, pad=True).pad_xy == pytest.approx((0.17, 0.17))
    assert SceneConfig.make(3, scale=2.0).side == pytest.approx(1.6)


def test_named_parts_and_collision_masks():
    s = Scene(SceneConfig.make(3, pad=True))
    m = s.model
    for body in ("fist", "red", "blue", "green"):
        assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body) >= 0
    for cam in ("top", "angled"):
        assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, cam) >= 0
    names = set(s.geom_names)
    walls = [f"wall_{d}" for d in ("north", "south", "east", "west")]
    borders = [f"border_{d}" for d in ("north", "south", "east", "west")]
    assert {"fist", "pad", "floor", "red_geom", *walls, *borders} <= names
    for w in walls:
        assert collide(m, "fist", w) and collide(m, "red_geom", w)
    for b in borders:
        assert collide(m, "red_geom", b) and not collide(m, "fist", b)
    assert collide(m, "fist", "red_geom") and collide(m, "red_geom", "blue_geom")
    assert collide(m, "red_geom", "floor") and not collide(m, "fist", "floor")
    for other in names - {"pad"}:
        assert not collide(m, "pad", other)
    # Free joints for the blocks, two slide joints and velocity actuators for the fist.
    assert m.njnt == 2 + 3 and m.nu == 2
    assert m.jnt_type[m.joint("red_joint").id] == mujoco.mjtJoint.mjJNT_FREE
    assert m.actuator_gainprm[0, 0] == pytest.approx(200.0)       # kv


def test_shapes_build():
    for shape, mj in (("box", mujoco.mjtGeom.mjGEOM_BOX), ("sphere", mujoco.mjtGeom.mjGEOM_SPHERE),
                      ("cylinder", mujoco.mjtGeom.mjGEOM_CYLINDER)):
        s = Scene(SceneConfig.make(2, shape=shape))
        assert s.model.geom("red_geom").type == mj
        assert s.model.body("red").mass[0] > 0.4
    mass = Scene(SceneConfig.make(2)).model.body("red").mass[0]
    assert mass == pytest.approx(0.12 ** 3 * 600)


def test_block_lists_and_mixed_blocks():
    c = SceneConfig.make([BlockConfig("green", shape="sphere"), {"colour": "red", "size": 0.1},
                          "blue"])
    assert c.colours == ("green", "red", "blue")
    assert c.properties["green"] == ("green", "sphere") and c.properties["blue"] == ("blue", "cube")
    assert c.object_names == ("fist", "green", "red", "blue")
    c = SceneConfig.make(2, colours=("blue", "green"), friction=0.5)
    assert c.colours == ("blue", "green") and c.blocks[1].friction == 0.5
    # A bigger block stays further inside the border.
    c = SceneConfig.make([BlockConfig("red"), BlockConfig("blue", size=0.16)])
    assert c.centre_limit(1) == pytest.approx(c.block_limit - 0.02)


def test_mixed_sizes_and_four_blocks_reset():
    env = PlayroomEnv(blocks=[BlockConfig("red"), BlockConfig("blue", size=0.16)])
    for seed in range(30):
        env.reset(seed=seed)
        assert np.all(np.abs(env.positions()["blue"]) <= env.config.centre_limit(1))
    # More than three blocks: the suites stop at three, so tasks are given explicitly.
    env = PlayroomEnv(blocks=4, tasks=["near(red, yellow)", "near(fist, cube)"])
    assert env.config.colours == ("red", "blue", "green", "yellow")
    env.reset(seed=0)
    with pytest.raises(ValueError):
        PlayroomEnv(blocks=4)           # no default suite for 4 blocks


@pytest.mark.parametrize("options, match", [
    (dict(blocks=10), "blocks must be between"),
    (dict(blocks=8, pad=True), "cannot be placed"),
    (dict(blocks=2, pad=True, pad_position=(0.0, 0.35)), "outside the arena"),
    (dict(blocks=2, pad=True, pad_position=(0.0,)), "two numbers"),
    (dict(blocks=2, pad_radius=0.0), "pad_radius"),
    (dict(blocks=2, fist_radius=0.5), "does not fit"),
    (dict(blocks=2, border_margin=0.45), "leaves no room"),
    (dict(blocks=2, size=0.6), "border_margin .* smaller than"),
    (dict(blocks=2, integrator="verlet"), "unknown integrator"),
    (dict(blocks=2, disable=("gravity_typo",)), "unknown MuJoCo flag"),
    (dict(blocks=2, iterations=0), "iterations"),
    (dict(blocks=2, episode_steps=2.5), "episode_steps"),
    (dict(blocks=2, eps_near=float("nan")), "eps_near"),
    (dict(blocks=["red", 3]), "a block is"),
    (dict(blocks=[{"colour": "red", "weight": 1}]), "bad block description"),
    (dict(blocks=2, colours=("red",)), "2 blocks but 1 colours"),
])
def test_validate_errors(options, match):
    with pytest.raises(ValueError, match=match):
        SceneConfig.make(**options)


def test_validate_on_direct_construction_and_replace():
    with pytest.raises(ValueError, match="size"):
        build_mjcf(SceneConfig(blocks=(BlockConfig("red", size=-1.0),)))
    c = SceneConfig.make(3, pad=True)
    with pytest.raises(ValueError, match="not a whole multiple"):
        c.replace(control_step=0.045)
    assert c.replace(timestep=0.005).n_substeps == 10


def test_accessors_read_and_write():
    s = Scene(SceneConfig.make(3, pad=True))
    s.set_block_xy("red", (0.1, -0.1), yaw=0.3)
    s.set_fist_xy((-0.2, 0.25))
    s.forward()
    np.testing.assert_allclose(s.block_xy("red"), [0.1, -0.1])
    np.testing.assert_allclose(s.fist_xy(), [-0.2, 0.25])
    assert s.block_z("red") == pytest.approx(0.06)
    # qpos and the body frames agree after a forward pass.
    np.testing.assert_allclose(s.data.body("red").xpos[:2], [0.1, -0.1])
    np.testing.assert_allclose(s.data.geom("fist").xpos, [-0.2, 0.25, 0.05])
    np.testing.assert_allclose(s.pad_xy(), [0.17, 0.17])
    assert set(s.positions()) == {"fist", "red", "blue", "green", "pad"}
    with pytest.raises(ValueError, match="no pad"):
        Scene(SceneConfig.make(2)).pad_xy()


def test_mjcf_is_readable_text():
    xml = build_mjcf(SceneConfig.make(3, pad=True))
    assert xml.startswith("<mujoco") and 'name="pad"' in xml and 'contype="0"' in xml
    assert 'integrator="Euler"' in xml and 'timestep="0.01"' in xml


def test_dict_round_trip_through_json():
    import json

    c = SceneConfig.make([BlockConfig("red", shape="sphere"), "blue", "green"], pad=True,
                         scale=1.5, pad_position=(0.1, 0.2), observation="full")
    back = SceneConfig.from_dict(json.loads(json.dumps(c.to_dict())))
    assert back == c
    assert SceneConfig.from_dict(SceneConfig().to_dict()) == SceneConfig()
