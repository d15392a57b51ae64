"""PlayroomEnv's Gymnasium contract: spaces, tasks, rewards, seeding, rendering, errors."""

from __future__ import annotations

import iu  # noqa: F401, I001  (first: MuJoCo's headless GL backend; registers iu/Playroom-v0)
import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from iu.playroom import ENV_ID, PlayroomEnv, SceneConfig, register
from iu.tasks import parse


def random_rollout(env, steps, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(steps):
        out.append(env.step(rng.uniform(-1, 1, 2).astype(np.float32)))
    return out


# ---- Gymnasium API -------------------------------------------------------------------------

@pytest.mark.parametrize("kwargs", [dict(blocks=2), dict(blocks=3, pad=True)])
def test_check_env_unwrapped(kwargs):
    check_env(gymnasium.make(ENV_ID, **kwargs).unwrapped)


@pytest.mark.filterwarnings("ignore:.*is different from the unwrapped version")
@pytest.mark.parametrize("kwargs", [dict(blocks=2), dict(blocks=3, pad=True,
                                                         render_mode="rgb_array")])
def test_check_env_wrapped(kwargs):
    check_env(gymnasium.make(ENV_ID, **kwargs))


def test_register_is_idempotent_and_time_limit_is_200():
    from iu.experiments.presets import EPISODE_STEPS  # the length runs are planned and read with
    from iu.playroom.scene import SceneConfig

    assert SceneConfig().episode_steps == EPISODE_STEPS == 200
    register()
    register()
    env = gymnasium.make(ENV_ID)
    assert env.spec.max_episode_steps == 200
    env.reset(seed=0)
    for t in range(200):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        assert not terminated
        assert truncated == (t == 199)


def test_unwrapped_steps_without_limit():
    env = PlayroomEnv()
    env.reset(seed=0)
    assert all(not (s[2] or s[3]) for s in random_rollout(env, 250))


@pytest.mark.parametrize("blocks, pad, k", [(2, False, 18), (3, False, 36), (3, True, 43)])
def test_default_task_counts(blocks, pad, k):
    env = PlayroomEnv(blocks=blocks, pad=pad)
    assert len(env.tasks) == len(env.task_names) == k
    _, info = env.reset(seed=0)
    assert info["rewards"].shape == (k,)
    _, _, _, _, info = env.step(np.zeros(2, np.float32))
    assert info["rewards"].dtype == np.float32 and info["rewards"].shape == (k,)


@pytest.mark.parametrize("kind, blocks, pad, k", [("near-far", 2, False, 6),
                                                   ("near-far", 3, False, 12),
                                                   ("pairs", 3, True, 36),
                                                   ("pad", 3, True, 7), ("pad", 2, True, 3)])
def test_suite_kinds(kind, blocks, pad, k):
    assert len(PlayroomEnv(blocks=blocks, pad=pad, tasks=kind).tasks) == k


def test_task_lists_and_intentional():
    env = PlayroomEnv(blocks=2, tasks=["near(red,blue)", parse("far(red, blue)")],
                      intentional="far(red,  blue)")
    assert env.task_names == ["near(red, blue)", "far(red, blue)"]
    assert env.intentional_index == 1
    assert PlayroomEnv(tasks="near(red, blue)").task_names == ["near(red, blue)"]
    # By canonical text, by formula (in any order), by index.
    env = PlayroomEnv(blocks=3, pad=True, intentional="gather_to_pad")
    assert env.task_names[env.intentional_index] == "gather_to_pad"
    formula = "near(green, pad) & near(red, pad) & near(blue, pad)"
    assert PlayroomEnv(blocks=3, pad=True, intentional=formula).intentional_index == 42
    assert PlayroomEnv(blocks=2, intentional="near(red, blue)").intentional_index == 16
    assert PlayroomEnv(blocks=2, intentional=5).intentional_index == 5


def test_reward_is_the_intentional_task_and_matches_evaluate():
    for kwargs in (dict(blocks=2, intentional="near(fist, red)"),
                   dict(blocks=3, pad=True, intentional="gather_to_pad")):
        env = PlayroomEnv(**kwargs)
        env.reset(seed=3)
        rng = np.random.default_rng(1)
        for _ in range(120):
            _, reward, _, _, info = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
            pos = env.positions()
            expected = [t.evaluate(pos) for t in env.tasks]
            np.testing.assert_array_equal(info["rewards"], np.array(expected, np.float32))
            assert reward == info["rewards"][env.intentional_index]
            props = env.config.properties
            assert [t.evaluate(pos, props) for t in env.tasks] == expected


def test_properties_select_shapes():
    env = PlayroomEnv(blocks=3, tasks=["near(fist, cube)", "near(fist, red+cube)"])
    env.reset(seed=0, options={"fist": (0.0, 0.0), "red": (0.1, 0.0), "blue": (-0.2, 0.2),
                               "green": (0.2, -0.2)})
    _, _, _, _, info = env.step(np.zeros(2, np.float32))
    assert info["rewards"].tolist() == [1.0, 1.0]
    with pytest.raises(ValueError):
        PlayroomEnv(blocks=2, tasks=["near(fist, sphere)"])   # no sphere in the scene


def test_observation_is_relative_to_fist():
    env = PlayroomEnv(blocks=3, pad=True)
    obs, _ = env.reset(seed=4)
    for _ in range(3):
        pos = env.positions()
        want = np.concatenate([pos[n] - pos["fist"] for n in ("red", "blue", "green", "pad")])
        np.testing.assert_array_equal(obs, want.astype(np.float32))
        assert obs.dtype == np.float32
        obs = env.step(np.array([0.7, -0.3], np.float32))[0]


def test_full_observation():
    env = PlayroomEnv(blocks=2, observation="full")
    obs, _ = env.reset(seed=0, options={"fist": (-0.3, -0.3), "red": (0.2, 0.2),
                                        "blue": (0.2, -0.2)})
    assert obs.shape == env.observation_space.shape == (2 * 2 + 4 + 2 * 2,)
    for _ in range(5):
        obs = env.step(np.array([1.0, 0.5], np.float32))[0]
    s = env.scene
    want = np.concatenate([s.block_xy("red") - s.fist_xy(), s.block_xy("blue") - s.fist_xy(),
                           s.fist_xy(), s.fist_velocity(), s.block_velocity("red"),
                           s.block_velocity("blue")]).astype(np.float32)
    np.testing.assert_array_equal(obs, want)
    assert np.allclose(s.fist_velocity(), [0.5, 0.25], atol=0.02)   # max speed 0.5 m/s


def test_task_input_masks_keep_the_columns_of_the_objects_each_task_names():
    env = PlayroomEnv(blocks=3, pad=True, observed=("pad", "red", "green"), observation="full",
                      tasks=["near(red, blue)", "near(fist, green)", "gather_to_pad", "near(fist, cube)"])
    # columns: pad, red, green (relative), fist xy, fist velocity, red and green velocities
    assert env.config.observation_columns == ("pad", "pad", "red", "red", "green", "green", None, None, None, None,
                                              "red", "red", "green", "green")
    np.testing.assert_array_equal(env.task_input_masks(), [
        [0, 0, 1, 1, 0, 0, 1, 1, 1, 1, 1, 1, 0, 0],  # red (blue is not observed)
        [0, 0, 0, 0, 1, 1, 1, 1, 1, 1, 0, 0, 1, 1],  # green
        [1] * 14,                                    # every block and the pad
        [0, 0, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1],  # every cube: red and green here
    ])
    assert env.task_input_masks().shape == (4, env.observation_space.shape[0])


def test_observed_objects_choose_and_order_the_relative_observation():
    """`observed` keeps only the named objects' fist-relative positions, in its order; the hidden
    block is still simulated and still in the tasks."""
    env = PlayroomEnv(blocks=3, pad=True, observed=("pad", "red"), tasks=["near(green, pad)"])
    obs, info = env.reset(seed=4, options={"green": (0.1, 0.1)})
    assert obs.shape == env.observation_space.shape == (4,)
    for _ in range(3):
        pos = env.positions()
        np.testing.assert_array_equal(obs, np.concatenate([pos["pad"] - pos["fist"], pos["red"] - pos["fist"]])
                                      .astype(np.float32))
        obs, _, _, _, info = env.step(np.array([0.7, -0.3], np.float32))
    assert "green" in env.positions() and info["rewards"].shape == (1,)
    # "full" adds the fist's place and velocity and the observed blocks' velocities only.
    full = PlayroomEnv(blocks=2, observed=("blue",), observation="full")
    obs = full.reset(seed=0, options={"fist": (-0.3, 0.0), "red": (-0.15, 0.0), "blue": (0.2, 0.2)})[0]
    assert obs.shape == full.observation_space.shape == (2 + 2 + 2 + 2,)
    for _ in range(12):  # the fist runs into red, which moves; blue stays still
        obs = full.step(np.array([1.0, 0.0], np.float32))[0]
    sc = full.scene
    assert np.linalg.norm(sc.block_velocity("red")) > 0.01
    np.testing.assert_array_equal(obs, np.concatenate([sc.block_xy("blue") - sc.fist_xy(), sc.fist_xy(),
                                                       sc.fist_velocity(), sc.block_velocity("blue")]).astype(np.float32))
    for bad in (("purple",), ("red", "red"), (), ("pad",), "red"):
        with pytest.raises(ValueError, match="observed must list distinct objects of this scene"):
            PlayroomEnv(blocks=2, observed=bad)


@pytest.mark.parametrize("kwargs, n_obs", [
    (dict(blocks=2), 4), (dict(blocks=3), 6), (dict(blocks=2, pad=True), 6),
    (dict(blocks=3, pad=True), 8), (dict(blocks=3, pad=True, scale=1.5), 8),
    (dict(blocks=2, shape="sphere"), 4), (dict(blocks=3, shape="cylinder"), 6),
    (dict(blocks=3, pad=True, observation="full"), 8 + 4 + 6),
])
def test_scene_variants_spaces(kwargs, n_obs):
    env = gymnasium.make(ENV_ID, **kwargs)
    u = env.unwrapped
    assert u.observation_space == gymnasium.spaces.Box(
        u.observation_space.low, u.observation_space.high, (n_obs,), np.float32)
    assert u.action_space == gymnasium.spaces.Box(-1, 1, (2,), np.float32)
    obs, _ = env.reset(seed=1)
    assert obs.shape == (n_obs,) and obs in env.observation_space
    for obs, *_ in random_rollout(env, 40):
        assert obs in env.observation_space
    side = 0.8 * kwargs.get("scale", 1.0)
    assert u.config.side == pytest.approx(side)
    assert np.all(u.observation_space.high[:2] == np.float32(side))


def test_pad_default_position_scales():
    for scale in (1.0, 1.5, 2.0):
        env = PlayroomEnv(blocks=3, pad=True, scale=scale)
        a = 0.8 * scale / 2 - 0.17 - 0.06
        np.testing.assert_allclose(env.positions()["pad"], [a, a])
    env = PlayroomEnv(blocks=2, pad=True, pad_position=(-0.1, 0.15))
    np.testing.assert_allclose(env.positions()["pad"], [-0.1, 0.15])


# ---- seeding -------------------------------------------------------------------------------

def test_seeded_reset_reproducible():
    a, b = PlayroomEnv(blocks=3, pad=True), PlayroomEnv(blocks=3, pad=True)
    oa, _ = a.reset(seed=11)
    ob, _ = b.reset(seed=11)
    np.testing.assert_array_equal(oa, ob)
    for name, xy in a.positions().items():
        np.testing.assert_array_equal(xy, b.positions()[name])
    oc, _ = b.reset(seed=12)
    assert not np.array_equal(oa, oc)
    od, _ = b.reset(seed=11)      # the same env again
    np.testing.assert_array_equal(oa, od)


def test_seeded_rollout_bit_reproducible():
    runs = []
    for _ in range(2):
        env = PlayroomEnv(blocks=3, pad=True)
        env.reset(seed=7)
        steps = random_rollout(env, 100, seed=3)
        runs.append((np.stack([s[0] for s in steps]), np.stack([s[4]["rewards"] for s in steps]),
                     env.data.qpos.copy(), env.data.qvel.copy()))
    for x, y in zip(*runs):
        assert np.array_equal(x, y)


def test_rendering_does_not_change_the_trajectory():
    plain, rendered = PlayroomEnv(blocks=2), PlayroomEnv(blocks=2, render_mode="rgb_array")
    actions = np.random.default_rng(0).uniform(-1, 1, (12, 2)).astype(np.float32)
    for env in (plain, rendered):
        env.reset(seed=2)
        for i, a in enumerate(actions):
            if env is rendered and i % 4 == 0:
                env.render()
            env.step(a)
    assert np.array_equal(plain.data.qpos, rendered.data.qpos)
    assert np.array_equal(plain.data.qvel, rendered.data.qvel)


def test_reset_constraints_over_many_seeds():
    for kwargs in (dict(blocks=3, pad=True), dict(blocks=3, pad=True, scale=1.5),
                   dict(blocks=2)):
        env = PlayroomEnv(**kwargs)
        c = env.config
        for seed in range(150):
            _, info = env.reset(seed=seed)
            pos = env.positions()
            blocks = [pos[colour] for colour in c.colours]
            for i, p in enumerate(blocks):
                assert np.all(np.abs(p) <= c.block_limit + 1e-12)
                for q in blocks[i + 1:]:
                    assert np.linalg.norm(p - q) >= 0.20
                if c.pad:
                    assert np.linalg.norm(p - pos["pad"]) >= c.eps_near
                # Not overlapping the fist; blocks at rest.
                assert np.linalg.norm(p - pos["fist"]) >= c.fist_radius + 0.06 * np.sqrt(2)
            assert np.all(np.abs(pos["fist"]) <= c.half_side - c.fist_radius)
            assert not env.data.qvel.any()
            # No near between blocks or block-pad holds at the start.
            for name, r in zip(env.task_names, info["rewards"]):
                if name.startswith("near(") and "fist" not in name or name == "gather_to_pad":
                    assert r == 0, (seed, name)


def test_reset_options_place_objects():
    env = PlayroomEnv(blocks=2)
    env.reset(seed=0, options={"red": (0.1, -0.2), "fist": (-0.3, 0.3)})
    np.testing.assert_allclose(env.positions()["red"], [0.1, -0.2])
    np.testing.assert_allclose(env.positions()["fist"], [-0.3, 0.3])
    with pytest.raises(ValueError, match="unknown camera"):
        env.render(camera="side")
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(options={"green": (0, 0)})
    with pytest.raises(ValueError, match="outside"):
        env.reset(options={"red": (0.3, 0)})


# ---- rendering -----------------------------------------------------------------------------

def test_render_both_cameras():
    env = gymnasium.make(ENV_ID, blocks=3, pad=True, render_mode="rgb_array")
    env.reset(seed=0)
    u = env.unwrapped
    images = {cam: u.render(camera=cam) for cam in ("top", "angled")}
    images["default"] = env.render()
    for img in images.values():
        assert img.shape == (480, 480, 3) and img.dtype == np.uint8
        assert img.std() > 10                     # not blank
    assert not np.array_equal(images["top"], images["angled"])
    np.testing.assert_array_equal(images["default"], images["top"])
    np.testing.assert_array_equal(u.render_camera("angled"), images["angled"])
    u.camera = "angled"
    np.testing.assert_array_equal(env.render(), images["angled"])
    small = PlayroomEnv(render_width=160, render_height=120, camera="angled")
    assert small.render().shape == (120, 160, 3)
    env.close()


# ---- errors (SPEC 5) -----------------------------------------------------------------------

@pytest.mark.parametrize("kwargs, match", [
    (dict(blocks=3, scale=0.5), "cannot be placed"),
    (dict(blocks=0), "blocks must be between"),
    (dict(blocks=True), "count"),
    (dict(blocks=3, pad=True, pad_position=(0.45, 0.0)), "outside the arena"),
    (dict(size=-0.1), "size must be a positive"),
    (dict(size=0.0), "size must be a positive"),
    (dict(density=0), "density"),
    (dict(friction=-1), "friction"),
    (dict(shape="cone"), "unknown block shape 'cone'"),
    (dict(colours=("red", "pink")), "unknown block colour 'pink'"),
    (dict(colours=("red", "red")), "distinct"),
    (dict(timestep=0.015), "not a whole multiple"),
    (dict(control_step=0.0), "control_step must be a positive"),
    (dict(scale=-1.0), "scale must be a positive"),
    (dict(observation="pixels"), "unknown observation 'pixels'"),
    (dict(frobnicate=1), "unknown scene option.*frobnicate"),
    (dict(solver="magic"), "unknown solver"),
    (dict(fist_kv=1000.0), "unstable"),
    (dict(border_margin=0.01), "border_margin"),
    (dict(episode_steps=0), "episode_steps"),
    (dict(tasks="near(red,"), "neither a suite kind"),
    (dict(tasks=[]), "empty"),
    (dict(tasks=["near(red, pad)"]), "pad"),
    (dict(tasks="pad"), "needs a scene with a pad"),
    (dict(intentional=18), "out of range"),
    (dict(intentional=-1), "out of range"),
    (dict(intentional=True), "intentional must be"),
    (dict(intentional="near(red, green)"), "available"),
    (dict(render_mode="human"), "unknown render_mode"),
    (dict(camera="side"), "unknown camera"),
    (dict(config="nope"), "SceneConfig"),
    (dict(blocks=3, config=SceneConfig.make(2)), "either as config"),
])
def test_bad_scenes_and_options_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PlayroomEnv(**kwargs)


def test_bad_scene_through_gymnasium_make():
    with pytest.raises(ValueError, match="cannot be placed"):
        gymnasium.make(ENV_ID, blocks=3, pad=True, scale=0.6)


def test_intentional_error_lists_tasks():
    with pytest.raises(ValueError) as e:
        PlayroomEnv(blocks=2, intentional="near(red, green)")
    assert "near(red, blue)" in str(e.value)


def test_config_and_options_together():
    config = SceneConfig.make(3, pad=True)
    env = PlayroomEnv(config=config, shape="sphere", max_speed=0.4)
    assert env.config.blocks[0].shape == "sphere" and env.config.max_speed == 0.4
    assert len(env.tasks) == 43
    assert PlayroomEnv(blocks=3, pad=True, config=config).config == config


@pytest.mark.parametrize("action, match", [
    (np.array([np.nan, 0.0], np.float32), "finite"),
    (np.array([0.0, np.inf]), "finite"),
    ([-np.inf, 0.0], "finite"),
    (np.zeros(3, np.float32), "shape"),
    (np.zeros((1, 2), np.float32), "shape"),
    ([0.1], "shape"),
    ("ab", "real numbers"),
    (None, "real numbers"),
    ([0.1, "x"], "real numbers"),
    (np.array([1 + 1j, 0]), "real numbers"),
])
def test_bad_actions_raise_and_change_nothing(action, match):
    env = PlayroomEnv(blocks=2)
    env.reset(seed=0)
    env.step(np.array([0.5, 0.5], np.float32))
    before = (env.data.qpos.copy(), env.data.qvel.copy(), env.data.ctrl.copy(), env.data.time)
    with pytest.raises(ValueError, match=match):
        env.step(action)
    after = (env.data.qpos, env.data.qvel, env.data.ctrl, env.data.time)
    for x, y in zip(before, after):
        assert np.array_equal(x, y)
    obs, *_ = env.step(np.array([0.1, -0.1], np.float32))  # still usable
    assert np.all(np.isfinite(obs))


def test_actions_are_clipped_and_accept_lists():
    a, b = PlayroomEnv(), PlayroomEnv()
    a.reset(seed=5)
    b.reset(seed=5)
    for _ in range(10):
        oa = a.step(np.array([7.0, -3.0], np.float32))[0]
        ob = b.step([1, -1])[0]
    np.testing.assert_array_equal(oa, ob)
