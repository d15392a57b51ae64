"""`PlayroomEnv`: the playroom as a Gymnasium environment with a vector of task rewards.

The step path is kept lean because it runs once per environment step of every training run:
one `mj_step` call for all substeps, one fancy-index read of the positions, one call of the
compiled task suite and one small float32 array for the observation.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import gymnasium
import mujoco
import numpy as np
from gymnasium import spaces

from iu.playroom.scene import Scene, SceneConfig
from iu.tasks import SUITE_KINDS, Task, compile_suite, find_task, parse, suite

_INF = math.inf
CAMERAS = ("top", "angled")
# Reset draws candidate layouts in batches and keeps the first that satisfies every constraint
# (exact rejection sampling: the layout is uniform over the allowed set).
_LAYOUT_BATCH = 64
_LAYOUT_BATCHES = 200
_FIST_CLEARANCE = 0.005   # gap between the fist and a block's bounding circle at reset


class PlayroomEnv(gymnasium.Env):
    """The IU playroom: a velocity-controlled fist, blocks, an optional pad and K task rewards.

    `reward` is the intentional task's reward; `info["rewards"]` holds all K (float32).
    Scene options (any `SceneConfig` field, or `size`/`shape`/`friction`/`density`/`colours`
    for every block) go in `**scene_options`, or pass a whole `config`; `camera` ("top" or
    "angled") is render()'s default camera.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, blocks: int | Sequence[Any] = 2, pad: bool = False, scale: float = 1.0,
                 tasks: str | Sequence[str | Task] | None = None, intentional: int | str | Task = 0,
                 render_mode: str | None = None, config: SceneConfig | None = None,
                 **scene_options: Any):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"unknown render_mode {render_mode!r}; known: "
                             f"{', '.join(self.metadata['render_modes'])} or None")
        camera = scene_options.pop("camera", "top")
        if config is None:
            config = SceneConfig.make(blocks, pad, scale, **scene_options)
        else:
            if not isinstance(config, SceneConfig):
                raise ValueError(f"config must be a SceneConfig, got {type(config).__name__}")
            # blocks/pad/scale keep their defaults unless they restate the config.
            n = len(config.blocks)
            if (blocks not in (2, n) or bool(pad) not in (False, config.pad)
                    or scale not in (1.0, config.scale)):
                raise ValueError(f"give the scene either as config or as blocks/pad/scale, not "
                                 f"both (config: {n} blocks, pad={config.pad}, "
                                 f"scale={config.scale}; got blocks={blocks!r}, pad={pad!r}, "
                                 f"scale={scale!r})")
            if scene_options:
                config = config.with_options(**scene_options)
            config.validate()
        self.config = config
        # A video plays at the speed of the scene: one frame per control step.
        self.metadata = {**self.metadata, "render_fps": 1.0 / config.control_dt}
        self.render_mode = render_mode
        self.camera = camera       # render()'s default camera
        if camera not in CAMERAS:
            raise ValueError(f"unknown camera {camera!r}; known: {', '.join(CAMERAS)}")

        self.tasks = self._resolve_tasks(tasks)
        self.task_names = [str(t) for t in self.tasks]
        self.compiled = compile_suite(self.tasks, config.object_names, config.properties,
                                      eps_near=config.eps_near, eps_far=config.eps_far)
        self.intentional_index = self._resolve_intentional(intentional)

        self.scene = Scene(config)
        self.model, self.data = self.scene.model, self.scene.data
        self._build_spaces()
        self._prepare_step()
        self._renderer: mujoco.Renderer | None = None
        self._render_data: mujoco.MjData | None = None
        # A valid state before the first reset (Gymnasium requires reset first, but a state that
        # is not the origin pile-up keeps accidental use harmless).
        self._place(*self._sample_layout(np.random.default_rng(0)))

    # ---- construction helpers --------------------------------------------------------
    def _resolve_tasks(self, tasks) -> list[Task]:
        n, pad = len(self.config.blocks), self.config.pad
        if tasks is None:
            return suite("full", n, pad)
        if isinstance(tasks, str):
            if tasks in SUITE_KINDS:
                if tasks == "pad" and not pad:
                    raise ValueError("the 'pad' suite needs a scene with a pad (pad=True)")
                return suite(tasks, n, pad)
            try:
                return [parse(tasks)]
            except ValueError as e:
                raise ValueError(f"tasks={tasks!r} is neither a suite kind "
                                 f"({', '.join(SUITE_KINDS)}) nor a task: {e}") from None
        if isinstance(tasks, Task):
            return [tasks]
        try:
            items = list(tasks)
        except TypeError:
            raise ValueError(f"tasks must be None, a suite kind ({', '.join(SUITE_KINDS)}) or "
                             f"a list of tasks, got {tasks!r}") from None
        if not items:
            raise ValueError("tasks is an empty list; give at least one task")
        return [parse(t) for t in items]

    def _resolve_intentional(self, intentional) -> int:
        k = len(self.tasks)
        if isinstance(intentional, (int, np.integer)) and not isinstance(intentional, bool):
            if 0 <= intentional < k:
                return int(intentional)
            raise ValueError(f"intentional index {intentional} is out of range: {k} tasks "
                             f"(0..{k - 1}): {self.task_names}")
        if isinstance(intentional, (str, Task)):
            query = parse(intentional)     # a syntax error says where
            try:
                return find_task(self.tasks, query)
            except ValueError:
                raise ValueError(f"intentional task {str(query)!r} is not among this env's "
                                 f"{k} tasks; available: {self.task_names}") from None
        raise ValueError(f"intentional must be a task index or task text, got {intentional!r}")

    def task_input_masks(self) -> np.ndarray:
        """(K, obs_dim) of 0 and 1: the observation columns of the objects that each head's task
        names (every observation is relative to the fist, so the fist's own columns are always
        kept). AgentConfig.head_inputs "task" gives head i only row i's columns."""
        c = self.config
        columns = c.observation_columns
        masks = np.zeros((len(self.tasks), len(columns)), dtype=np.float32)
        for i, task in enumerate(self.tasks):
            named = set(task.objects(c.object_names, c.properties))
            masks[i] = [col is None or col in named for col in columns]
        return masks

    @property
    def reward_bounds(self) -> tuple[float, float]:
        """The smallest and largest reward any of the env's tasks can give (a count task's can
        exceed 1)."""
        return 0.0, float(max(1, self.compiled.max_value))

    @property
    def episode_steps(self) -> int:
        """An episode's length in control steps: the time limit (the playroom never terminates)."""
        return self.config.episode_steps

    def _build_spaces(self) -> None:
        c = self.config
        n_rel = 2 * len(c.observed_objects)
        # An object's centre and the fist's both lie within +-L/2, so relative positions
        # within +-L.
        low = [-c.side] * n_rel
        high = [c.side] * n_rel
        if c.observation == "full":
            low += [-c.half_side] * 2 + [-_INF] * (2 + 2 * len(c.observed_blocks))
            high += [c.half_side] * 2 + [_INF] * (2 + 2 * len(c.observed_blocks))
        self.observation_space = spaces.Box(np.array(low, np.float32), np.array(high, np.float32),
                                            dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)

    def _prepare_step(self) -> None:
        """Precompute everything the step path indexes, so a step does no look-ups."""
        c, s = self.config, self.scene
        idx = list(s.fist_qpos)
        for colour in c.colours:
            idx += [s.block_qpos[colour], s.block_qpos[colour] + 1]
        self._xy_index = np.array(idx, dtype=np.intp)
        self._pad_list = list(c.pad_xy) if c.pad else []
        vidx = list(s.fist_qvel)
        for colour in c.observed_blocks:  # a hidden block's velocity is hidden too
            vidx += [s.block_qvel[colour], s.block_qvel[colour] + 1]
        self._vel_index = np.array(vidx, dtype=np.intp)
        self._full_obs = c.observation == "full"
        # Each observed object's index in the flat xy list (fist, blocks in colour order, pad).
        self._observed_index = [c.object_names.index(name) for name in c.observed_objects]
        self._nsub = c.n_substeps
        self._speed = float(c.max_speed)
        self._qpos = self.data.qpos     # views into MjData: stable for the env's life
        self._qvel = self.data.qvel
        self._ctrl = self.data.ctrl
        # The relative observation as one generated expression over the flat xy list:
        # lambda xy: array((xy[2] - xy[0], xy[3] - xy[1], ...), float32), which is 2.5x faster
        # than building it with list slicing (the step's largest cost after the rewards).
        terms = ", ".join(f"xy[{2 * i + k}] - xy[{k}]" for i in self._observed_index for k in (0, 1))
        self._relative = eval(f"lambda xy: _array(({terms},), _float32)",  # noqa: S307
                              {"_array": np.array, "_float32": np.float32})

    # ---- the step path ---------------------------------------------------------------
    def _observe(self, xy: list) -> np.ndarray:
        obs = self._relative(xy)
        if self._full_obs:
            extra = xy[:2] + self._qvel[self._vel_index].tolist()
            obs = np.concatenate((obs, np.array(extra, dtype=np.float32)))
        return obs

    def step(self, action):
        """Apply `action` (2-D velocity in [-1, 1], clipped) for one control step."""
        if type(action) is np.ndarray and action.shape == (2,) and action.dtype.kind == "f":
            a0, a1 = action.tolist()
        else:
            a0, a1 = self._coerce_action(action)
        # NaN fails both comparisons, +-inf one: either way nothing has been changed yet.
        if not (-_INF < a0 < _INF and -_INF < a1 < _INF):
            raise ValueError(f"action must be finite, got {action!r}; the env was not stepped")
        s = self._speed
        ctrl = self._ctrl
        ctrl[0] = (1.0 if a0 > 1.0 else -1.0 if a0 < -1.0 else a0) * s
        ctrl[1] = (1.0 if a1 > 1.0 else -1.0 if a1 < -1.0 else a1) * s
        mujoco.mj_step(self.model, self.data, nstep=self._nsub)
        xy = self._qpos[self._xy_index].tolist() + self._pad_list
        rewards = self.compiled(xy)
        obs = self._observe(xy) if self._full_obs else self._relative(xy)
        return obs, float(rewards[self.intentional_index]), False, False, {"rewards": rewards}

    def _coerce_action(self, action) -> tuple[float, float]:
        try:
            a = np.asarray(action)
            if a.dtype.kind not in "fiu":   # complex, strings, objects, booleans: not actions
                raise TypeError
            a = a.astype(np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"action must be 2 real numbers, got {action!r}") from None
        if a.shape != (2,):
            raise ValueError(f"action must have shape (2,), got shape {a.shape}: {action!r}")
        return float(a[0]), float(a[1])

    # ---- reset -----------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """New episode: blocks at rest, >= block_spacing apart and away from the pad; fist free.

        `options` may fix some positions: `{"fist": (x, y), "red": (x, y), ...}` (not
        checked against the reset constraints, only against the arena; for tests and demos).
        """
        fixed = self._check_fixed(options)   # before seeding: a bad call changes nothing
        super().reset(seed=seed)
        blocks, fist = self._sample_layout(self.np_random)
        for i, colour in enumerate(self.config.colours):
            if colour in fixed:
                blocks[i] = fixed[colour]
        if "fist" in fixed:
            fist = fixed["fist"]
        self._place(blocks, fist)
        xy = self._qpos[self._xy_index].tolist() + self._pad_list
        return self._observe(xy), {"rewards": self.compiled(xy)}

    def _check_fixed(self, options) -> dict[str, tuple[float, float]]:
        if options is None:
            return {}
        if not isinstance(options, dict):
            raise ValueError(f"reset options must be a dict, got {options!r}")
        names = ("fist",) + self.config.colours
        out = {}
        for name, value in options.items():
            if name not in names:
                raise ValueError(f"unknown reset option {name!r}; known: {', '.join(names)}")
            try:
                x, y = (float(v) for v in value)
            except (TypeError, ValueError):
                raise ValueError(f"reset option {name} must be an (x, y) pair, got {value!r}") \
                    from None
            lim = (self.config.half_side - self.config.fist_radius if name == "fist"
                   else self.config.centre_limit(self.config.colours.index(name)))
            if not (abs(x) <= lim and abs(y) <= lim):
                raise ValueError(f"reset position of {name} ({x:g}, {y:g}) is outside "
                                 f"|x|, |y| <= {lim:g}")
            out[name] = (x, y)
        return out

    def _sample_layout(self, rng: np.random.Generator):
        """Block centres and a fist position satisfying SPEC's reset constraints."""
        c = self.config
        n = len(c.blocks)
        lims = np.array([c.centre_limit(i) for i in range(n)])
        pad = np.array(c.pad_xy) if c.pad else None
        blocks = None
        for _ in range(_LAYOUT_BATCHES):
            cand = rng.uniform(-1.0, 1.0, size=(_LAYOUT_BATCH, n, 2)) * lims[None, :, None]
            ok = np.ones(_LAYOUT_BATCH, dtype=bool)
            if pad is not None:
                ok &= (np.linalg.norm(cand - pad, axis=2) >= c.min_pad_distance()).all(axis=1)
            for i in range(n):
                for j in range(i + 1, n):
                    ok &= np.linalg.norm(cand[:, i] - cand[:, j], axis=1) >= \
                        c.min_block_distance(i, j)
            hits = np.flatnonzero(ok)
            if len(hits):
                blocks = [tuple(map(float, p)) for p in cand[hits[0]]]
                break
        if blocks is None:
            raise ValueError(
                f"could not place {n} blocks {c.block_spacing:g} m apart inside the border in "
                f"{_LAYOUT_BATCH * _LAYOUT_BATCHES} random tries: the scene is too crowded")
        radii = np.array([b.radius_xy for b in c.blocks]) + c.fist_radius + _FIST_CLEARANCE
        centres = np.array(blocks)
        lim = c.half_side - c.fist_radius
        for _ in range(_LAYOUT_BATCHES):
            cand = rng.uniform(-lim, lim, size=(_LAYOUT_BATCH, 2))
            dist = np.linalg.norm(cand[:, None, :] - centres[None], axis=2)
            hits = np.flatnonzero((dist >= radii).all(axis=1))
            if len(hits):
                return blocks, tuple(map(float, cand[hits[0]]))
        raise ValueError("could not find a free spot for the fist: the scene is too crowded")

    def _place(self, blocks, fist) -> None:
        m, d, s = self.model, self.data, self.scene
        mujoco.mj_resetData(m, d)
        for colour, xy in zip(self.config.colours, blocks):
            s.set_block_xy(colour, xy)
        s.set_fist_xy(fist)
        mujoco.mj_forward(m, d)

    # ---- reading, rendering ----------------------------------------------------------
    def positions(self) -> dict[str, np.ndarray]:
        """Object name -> xy (float64) for the fist, each block by colour, and the pad."""
        return self.scene.positions()

    def render(self, camera: str | None = None):
        """An RGB uint8 image (H, W, 3) from camera `top` (default) or `angled`.

        Renders whatever the render_mode (Gymnasium's `rgb_array` or None), on a copy of the
        state, so rendering never changes the trajectory.
        """
        camera = self.camera if camera is None else camera
        if camera not in CAMERAS:
            raise ValueError(f"unknown camera {camera!r}; known: {', '.join(CAMERAS)}")
        if self._renderer is None:
            try:
                self._renderer = mujoco.Renderer(self.model, self.config.render_height,
                                                 self.config.render_width)
            except mujoco.FatalError as e:
                # MuJoCo fixes its GL backend when it is first imported.
                raise RuntimeError(
                    f"could not create an offscreen OpenGL context ({e}). Set MUJOCO_GL=egl "
                    "(or osmesa) in the environment, or import iu before mujoco") from None
            self._render_data = mujoco.MjData(self.model)
        mujoco.mj_copyData(self._render_data, self.model, self.data)
        mujoco.mj_forward(self.model, self._render_data)
        self._renderer.update_scene(self._render_data, camera=camera)
        return self._renderer.render()

    def render_camera(self, camera: str) -> np.ndarray:
        """`render(camera=camera)`."""
        return self.render(camera=camera)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        super().close()

    def __repr__(self) -> str:
        c = self.config
        return (f"PlayroomEnv(blocks={len(c.blocks)}, pad={c.pad}, scale={c.scale}, "
                f"tasks={len(self.tasks)}, "
                f"intentional={self.task_names[self.intentional_index]!r})")
