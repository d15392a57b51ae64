"""The playroom scene: a `SceneConfig`, the MJCF built from it, and named physics accessors.

Everything the paper names as configurable lives in `SceneConfig` (SPEC 1 gives the defaults).
`build_mjcf(config)` turns a config into MJCF text; `Scene(config)` compiles it and gives
dm_control-style named access (`fist_xy()`, `block_xy("red")`, ...) to the state.

Collision classes (MuJoCo collides two geoms when `contype1 & conaffinity2` or
`contype2 & conaffinity1` is non-zero); each geom's `contype` is its class bit and its
`conaffinity` lists the classes it touches:

    blocks  -> blocks, fist, floor, walls, border
    fist    -> walls only (it touches blocks through the blocks' mask; never floor or border)
    floor, walls, border: passive (blocks and the fist find them)
    pad     -> nothing (contype = conaffinity = 0)

MuJoCo takes the larger friction of two touching geoms, so blocks keep their own friction
against everything, while the fist, the walls and the border get a low 0.1: the fist slides
along a wall it is pushed against instead of grinding to a halt.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping, Sequence

import mujoco
import numpy as np

# RGBA of each colour a block may have; a block's colour is also its object name.
COLOURS: dict[str, tuple[float, float, float, float]] = {
    "red": (0.85, 0.16, 0.14, 1.0),
    "blue": (0.16, 0.33, 0.85, 1.0),
    "green": (0.15, 0.65, 0.22, 1.0),
    "yellow": (0.92, 0.8, 0.12, 1.0),
    "orange": (0.95, 0.5, 0.1, 1.0),
    "purple": (0.5, 0.2, 0.7, 1.0),
    "cyan": (0.1, 0.75, 0.8, 1.0),
    "magenta": (0.85, 0.2, 0.65, 1.0),
}
# SPEC's order; blocks beyond three take the rest of the palette (the task suites stop at 3).
DEFAULT_COLOURS = tuple(COLOURS)
SHAPES = ("box", "sphere", "cylinder")
# The task language's shape property for each MuJoCo shape (a box block is a `cube`).
SHAPE_PROPERTY = {"box": "cube", "sphere": "sphere", "cylinder": "cylinder"}
OBSERVATIONS = ("relative", "full")
SOLVERS = ("Newton", "CG", "PGS")
INTEGRATORS = ("Euler", "implicitfast", "implicit", "RK4")
# MuJoCo features the playroom never uses (no joint limits, friction loss, springs, dampers or
# equalities; a handful of primitive geoms, so no mesh midphase): switching them off saves ~10%.
UNUSED_FEATURES = ("frictionloss", "limit", "equality", "spring", "damper", "midphase")
_FLAG_NAMES = UNUSED_FEATURES + ("warmstart", "filterparent", "island", "nativeccd",
                                 "eulerdamp", "refsafe", "sensor", "clampctrl")

# Collision class bits.
_BLOCK, _FIST, _FLOOR, _WALL, _BORDER = 1, 2, 4, 8, 16


@dataclass(frozen=True)
class BlockConfig:
    """One block: colour (also its name), size (side or diameter, m), shape, friction, density."""

    colour: str = "red"
    size: float = 0.12
    shape: str = "box"
    friction: float = 1.0
    density: float = 600.0

    @property
    def half(self) -> float:
        """Smallest centre-to-surface distance in the xy plane (where the border stops it)."""
        return self.size / 2

    @property
    def radius_xy(self) -> float:
        """Radius of the block's footprint's bounding circle (a box's half-diagonal)."""
        return self.size / math.sqrt(2) if self.shape == "box" else self.size / 2

    def validate(self) -> None:
        """Raise ValueError naming the first bad field."""
        if self.colour not in COLOURS:
            raise ValueError(f"unknown block colour {self.colour!r}; known: {', '.join(COLOURS)}")
        if self.shape not in SHAPES:
            raise ValueError(f"unknown block shape {self.shape!r}; known: {', '.join(SHAPES)}")
        for name in ("size", "density"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"block {self.colour}: {name} must be a positive number, "
                                 f"got {v!r}")
        if not (isinstance(self.friction, (int, float)) and math.isfinite(self.friction)
                and self.friction >= 0):
            raise ValueError(f"block {self.colour}: friction must be >= 0, got {self.friction!r}")


def _default_blocks() -> tuple[BlockConfig, ...]:
    return tuple(BlockConfig(colour=c) for c in DEFAULT_COLOURS[:2])


@dataclass(frozen=True)
class SceneConfig:
    """Everything configurable about the playroom. Lengths in m, times in s (SPEC 1 defaults).

    Use `SceneConfig.make(blocks=3, pad=True, scale=1.5, shape="sphere", ...)` for the common
    cases; block-level options (`size`, `shape`, `friction`, `density`, `colours`) apply to
    every block there.
    """

    blocks: tuple[BlockConfig, ...] = field(default_factory=_default_blocks)
    scale: float = 1.0
    base_side: float = 0.8            # arena side at scale 1
    border_margin: float = 0.17       # block centres stay within L/2 - margin
    pad: bool = False
    pad_position: tuple[float, float] | None = None  # None: (+a, +a), a = L/2 - margin - 0.06
    pad_radius: float = 0.10
    fist_radius: float = 0.05
    fist_height: float = 0.05         # height of the fist's centre
    fist_mass: float = 2.0
    # Velocity-actuator gain, N per m/s of speed error. kv * timestep / mass = 1 makes explicit
    # Euler reach the commanded speed in one substep (deadbeat); pushing one block (10 N of
    # friction) costs 0.05 m/s of speed.
    fist_kv: float = 200.0
    fist_force: float = 60.0          # force limit, N: 3 blocks' floor friction is ~31 N
    max_speed: float = 0.5            # |action| = 1 -> this speed, m/s
    control_step: float = 0.05
    timestep: float = 0.01
    episode_steps: int = 200
    observation: str = "relative"
    # The objects whose fist-relative (x, y) the observation holds, in this order; None: every
    # block in colour order, then the pad. Leaving a block out hides it from the agent only: it
    # is still in the scene and in the tasks (a diagnostic of what the agent must attend to).
    observed: tuple[str, ...] | None = None
    block_spacing: float = 0.20       # minimum distance between block centres at reset
    pad_clearance: float = 0.02       # at reset, block-pad distance >= eps_near + this
    eps_near: float = 0.15
    eps_far: float = 0.40
    solver: str = "Newton"
    iterations: int = 20
    ls_iterations: int = 10
    # Euler is ~20% faster than implicitfast here and stable while kv * timestep / mass < 2.
    integrator: str = "Euler"
    disable: tuple[str, ...] = UNUSED_FEATURES   # MuJoCo <flag>s switched off
    render_width: int = 480
    render_height: int = 480

    # ---- construction -------------------------------------------------------------------
    @classmethod
    def make(cls, blocks: int | Sequence[Any] = 2, pad: bool = False, scale: float = 1.0,
             **options: Any) -> "SceneConfig":
        """Build a config from a block count (or list of colours/BlockConfigs/dicts) and options.

        Options are SceneConfig fields or the per-block fields `size`, `shape`, `friction`,
        `density` (applied to every block) and `colours` (a sequence of colour names).
        Raises ValueError for unknown options or impossible scenes.
        """
        if isinstance(blocks, bool) or not isinstance(blocks, (int, np.integer)):
            return cls(pad=bool(pad), scale=scale).with_options(blocks=blocks, **options)
        return cls(pad=bool(pad), scale=scale).with_options(blocks=int(blocks), **options)

    def with_options(self, **options: Any) -> "SceneConfig":
        """A validated copy with options applied (as in `make`; `blocks` replaces the blocks)."""
        block_keys = {f.name for f in dataclasses.fields(BlockConfig)} - {"colour"}
        scene_keys = {f.name for f in dataclasses.fields(type(self))}
        per_block = {k: options.pop(k) for k in list(options) if k in block_keys}
        colours = options.pop("colours", None)
        unknown = sorted(set(options) - scene_keys)
        if unknown:
            raise ValueError(
                f"unknown scene option(s) {', '.join(unknown)}; known: "
                f"{', '.join(sorted(scene_keys | block_keys | {'colours'}))}")
        if "blocks" in options or colours is not None:
            blocks = options.pop("blocks", len(self.blocks))
            options["blocks"] = _make_blocks(blocks, colours, per_block)
        elif per_block:
            options["blocks"] = tuple(dataclasses.replace(b, **per_block) for b in self.blocks)
        for key in ("pad_position", "disable", "observed"):
            if options.get(key) is not None and not isinstance(options[key], str):
                try:
                    options[key] = tuple(options[key])
                except TypeError:
                    raise ValueError(f"scene option {key} must be a sequence, "
                                     f"got {options[key]!r}") from None
        if options.get("pad_position") is not None:
            try:
                options["pad_position"] = tuple(float(v) for v in options["pad_position"])
            except (TypeError, ValueError):
                raise ValueError("pad_position must be two numbers, got "
                                 f"{options['pad_position']!r}") from None
            if len(options["pad_position"]) != 2:
                raise ValueError(f"pad_position must be two numbers (x, y), got "
                                 f"{options['pad_position']!r}")
        config = dataclasses.replace(self, **options)
        config.validate()
        return config

    def to_dict(self) -> dict[str, Any]:
        """Plain data (lists, dicts, numbers, strings) for JSON; `from_dict` inverts it."""
        d = dataclasses.asdict(self)
        d["blocks"] = [dict(b) for b in d["blocks"]]
        for key in ("pad_position", "disable", "observed"):
            d[key] = None if d[key] is None else list(d[key])
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "SceneConfig":
        """The config `to_dict` wrote (validated; unknown keys are errors)."""
        d = dict(d)
        return cls.make(d.pop("blocks", 2), d.pop("pad", False), d.pop("scale", 1.0), **d)

    def replace(self, **changes: Any) -> "SceneConfig":
        """A validated copy with some fields (or per-block options) changed."""
        return self.with_options(**changes)

    # ---- derived quantities -------------------------------------------------------------
    @property
    def side(self) -> float:
        """Arena side L."""
        return self.base_side * self.scale

    arena_side = side       # the names iu.experiments uses

    @property
    def control_dt(self) -> float:
        """Seconds per control step (`control_step`)."""
        return self.control_step

    @property
    def half_side(self) -> float:
        return self.side / 2

    @property
    def block_limit(self) -> float:
        """Block centres stay within |x|, |y| <= this (L/2 - margin)."""
        return self.half_side - self.border_margin

    @property
    def n_substeps(self) -> int:
        return int(round(self.control_step / self.timestep))

    @property
    def colours(self) -> tuple[str, ...]:
        return tuple(b.colour for b in self.blocks)

    @property
    def pad_xy(self) -> tuple[float, float]:
        if self.pad_position is not None:
            return (float(self.pad_position[0]), float(self.pad_position[1]))
        a = self.block_limit - 0.06
        return (a, a)

    @property
    def object_names(self) -> tuple[str, ...]:
        """Task objects in the fixed order: fist, blocks, then pad if present."""
        return ("fist",) + self.colours + (("pad",) if self.pad else ())

    @property
    def properties(self) -> dict[str, tuple[str, ...]]:
        """Each object's properties for the task language."""
        props: dict[str, tuple[str, ...]] = {"fist": ("fist",)}
        for b in self.blocks:
            props[b.colour] = (b.colour, SHAPE_PROPERTY[b.shape])
        if self.pad:
            props["pad"] = ("pad",)
        return props

    @property
    def observed_objects(self) -> tuple[str, ...]:
        """The objects in the relative observation, in its order (see `observed`)."""
        if self.observed is None:
            return self.object_names[1:]
        return tuple(self.observed)

    @property
    def observed_blocks(self) -> tuple[str, ...]:
        """The blocks among `observed_objects` (whose velocities the "full" observation holds)."""
        return tuple(n for n in self.observed_objects if n != "pad")

    @property
    def observation_columns(self) -> tuple[str | None, ...]:
        """The object each observation column describes, in column order (None: the fist's own
        position and velocity, in the "full" observation)."""
        columns: list[str | None] = [n for n in self.observed_objects for _ in (0, 1)]
        if self.observation == "full":
            columns += [None] * 4 + [n for n in self.observed_blocks for _ in (0, 1)]
        return tuple(columns)

    @property
    def obs_dim(self) -> int:
        return len(self.observation_columns)

    def centre_limit(self, i: int) -> float:
        """Block i's centre stays within |x|, |y| <= this (less than block_limit if bigger)."""
        min_half = min(b.half for b in self.blocks)
        return self.block_limit - (self.blocks[i].half - min_half)

    def min_block_distance(self, i: int, j: int) -> float:
        """Minimum centre distance between blocks i and j at reset (spacing, or no overlap)."""
        return max(self.block_spacing, self.blocks[i].radius_xy + self.blocks[j].radius_xy)

    def min_pad_distance(self) -> float:
        return self.eps_near + self.pad_clearance

    # ---- validation ---------------------------------------------------------------------
    def validate(self) -> None:
        """Raise ValueError naming the problem if this scene cannot be built or reset."""
        def positive(name: str) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or v <= 0:
                raise ValueError(f"scene option {name} must be a positive number, got {v!r}")

        def non_negative(name: str) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or v < 0:
                raise ValueError(f"scene option {name} must be >= 0, got {v!r}")

        for name in ("scale", "base_side", "pad_radius", "fist_radius", "fist_height",
                     "fist_mass", "fist_kv", "fist_force", "max_speed", "control_step",
                     "timestep", "eps_near", "eps_far"):
            positive(name)
        for name in ("border_margin", "block_spacing", "pad_clearance"):
            non_negative(name)
        for name in ("episode_steps", "iterations", "ls_iterations", "render_width",
                     "render_height"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"scene option {name} must be a positive integer, got {v!r}")
        if self.observation not in OBSERVATIONS:
            raise ValueError(f"unknown observation {self.observation!r}; "
                             f"known: {', '.join(OBSERVATIONS)}")
        if self.observed is not None:
            known = self.object_names[1:]
            names = self.observed if isinstance(self.observed, tuple) else ()
            bad = [n for n in names if n not in known]
            if not names or bad or len(set(names)) != len(names):
                raise ValueError(f"observed must list distinct objects of this scene ({', '.join(known)}), "
                                 f"at least one, as a sequence of names; got {self.observed!r}")
        if self.solver not in SOLVERS:
            raise ValueError(f"unknown solver {self.solver!r}; known: {', '.join(SOLVERS)}")
        if self.integrator not in INTEGRATORS:
            raise ValueError(f"unknown integrator {self.integrator!r}; "
                             f"known: {', '.join(INTEGRATORS)}")
        if self.integrator == "Euler" and self.fist_kv * self.timestep / self.fist_mass >= 2:
            raise ValueError(
                f"fist_kv * timestep / fist_mass = "
                f"{self.fist_kv * self.timestep / self.fist_mass:g} >= 2: the fist's velocity "
                "actuator is unstable under Euler integration (lower kv or the timestep, raise "
                "the mass, or use integrator='implicitfast')")
        bad = [f for f in self.disable if f not in _FLAG_NAMES]
        if not isinstance(self.disable, tuple) or bad:
            raise ValueError(f"unknown MuJoCo flag(s) {bad} in disable; known: "
                             f"{', '.join(_FLAG_NAMES)}")
        ratio = self.control_step / self.timestep
        if ratio < 1 - 1e-9 or abs(ratio - round(ratio)) > 1e-6 * ratio:
            raise ValueError(f"control_step {self.control_step} is not a whole multiple of the "
                             f"physics timestep {self.timestep}")
        if not isinstance(self.blocks, tuple) or not self.blocks:
            raise ValueError("a scene needs at least one block (a tuple of BlockConfig)")
        seen: set[str] = set()
        for b in self.blocks:
            if not isinstance(b, BlockConfig):
                raise ValueError(f"blocks must be BlockConfig instances, got {b!r}")
            b.validate()
            if b.colour in seen:
                raise ValueError(f"two blocks are {b.colour}; block colours name the blocks and "
                                 "must be distinct")
            seen.add(b.colour)
        L2 = self.half_side
        if 2 * self.fist_radius >= self.side:
            raise ValueError(f"the fist (radius {self.fist_radius}) does not fit in an arena of "
                             f"side {self.side:g}")
        min_half = min(b.half for b in self.blocks)
        if self.border_margin < min_half:
            raise ValueError(f"border_margin {self.border_margin} is smaller than a block's "
                             f"half-size {min_half}: the outer wall, not the border, would stop "
                             "blocks")
        if self.block_limit <= 0:
            raise ValueError(f"border_margin {self.border_margin} leaves no room for blocks in an "
                             f"arena of side {self.side:g}")
        for i, b in enumerate(self.blocks):
            if self.centre_limit(i) < 0:
                raise ValueError(f"block {b.colour} (size {b.size}) does not fit inside the border")
        if self.pad:
            px, py = self.pad_xy
            if not (math.isfinite(px) and math.isfinite(py)):
                raise ValueError(f"pad_position must be finite, got {self.pad_position!r}")
            if max(abs(px), abs(py)) + self.pad_radius > L2 + 1e-9:
                raise ValueError(f"pad at ({px:g}, {py:g}) with radius {self.pad_radius:g} lies "
                                 f"outside the arena (|x|, |y| <= {L2:g})")
        if _greedy_placement(self) is None:
            raise ValueError(
                f"{len(self.blocks)} blocks cannot be placed {self.block_spacing:g} m apart inside "
                f"the border (block centres within +-{self.block_limit:g} m)"
                + (f" and {self.min_pad_distance():g} m from the pad" if self.pad else ""))


def _make_blocks(blocks: int | Sequence[Any], colours: Sequence[str] | None,
                 per_block: Mapping[str, Any]) -> tuple[BlockConfig, ...]:
    if isinstance(blocks, bool):
        raise ValueError(f"blocks must be a count or a list of blocks, got {blocks!r}")
    if isinstance(blocks, (int, np.integer)):
        n = int(blocks)
        names = tuple(colours) if colours is not None else DEFAULT_COLOURS
        if colours is not None and len(names) != n:
            raise ValueError(f"{n} blocks but {len(names)} colours given")
        if n < 1 or n > len(names):
            raise ValueError(f"blocks must be between 1 and {len(names)} (one per colour: "
                             f"{', '.join(names)}), got {n}")
        return tuple(BlockConfig(colour=c, **per_block) for c in names[:n])
    if colours is not None:
        raise ValueError("give colours either in blocks or in colours, not both")
    out = []
    try:
        items = list(blocks)
    except TypeError:
        raise ValueError(f"blocks must be a count or a list of blocks, got {blocks!r}") from None
    for b in items:
        if isinstance(b, BlockConfig):
            out.append(dataclasses.replace(b, **per_block))
        elif isinstance(b, str):
            out.append(BlockConfig(colour=b, **per_block))
        elif isinstance(b, Mapping):
            try:
                out.append(BlockConfig(**{**per_block, **b}))
            except TypeError as e:
                raise ValueError(f"bad block description {dict(b)!r}: {e}") from None
        else:
            raise ValueError(f"a block is a colour, a dict or a BlockConfig, got {b!r}")
    return tuple(out)


def _greedy_placement(config: SceneConfig, step: float = 0.005) -> list[tuple[float, float]] | None:
    """Place blocks greedily on a fine grid (largest first); None if they do not all fit.

    A constructive proof that reset's rejection sampling has something to find.
    """
    lim = config.block_limit
    n = int(math.floor(2 * lim / step)) + 1
    grid = np.linspace(-lim, lim, n) if n > 1 else np.zeros(1)
    gx, gy = np.meshgrid(grid, grid, indexing="ij")
    free = np.ones(gx.shape, dtype=bool)
    if config.pad:
        px, py = config.pad_xy
        free &= np.hypot(gx - px, gy - py) >= config.min_pad_distance()
    placed: list[tuple[float, float]] = [(0.0, 0.0)] * len(config.blocks)
    done: list[int] = []
    for i in sorted(range(len(config.blocks)), key=lambda k: -config.blocks[k].radius_xy):
        lim_i = config.centre_limit(i) + 1e-12
        ok = free & (np.abs(gx) <= lim_i) & (np.abs(gy) <= lim_i)
        for j in done:
            x, y = placed[j]
            ok &= np.hypot(gx - x, gy - y) >= config.min_block_distance(i, j)
        idx = np.argwhere(ok)
        if len(idx) == 0:
            return None
        a, b = idx[0]
        placed[i] = (float(grid[a]), float(grid[b]))
        done.append(i)
    return placed


# ---- MJCF ---------------------------------------------------------------------------------

def _f(*values: float) -> str:
    return " ".join(f"{v:.6g}" for v in values)


def build_mjcf(config: SceneConfig) -> str:
    """The MJCF text of the scene described by `config` (validated first)."""
    config.validate()
    L2 = config.half_side
    lim = config.block_limit
    wall_h, wall_t = 0.08, 0.05                      # wall half-height and half-thickness
    border_in = lim + min(b.half for b in config.blocks)   # inner face of the border
    border_h, border_t = 0.075, 0.01                 # a thin frame taller than a block
    cam_top = (L2 + 0.08) / math.tan(math.radians(22.5))    # fovy 45 sees the walls
    fr, fz = config.fist_radius, config.fist_height

    walls = []
    for name, (x, y, hx, hy) in {
        "wall_north": (0, L2 + wall_t, L2 + 2 * wall_t, wall_t),
        "wall_south": (0, -L2 - wall_t, L2 + 2 * wall_t, wall_t),
        "wall_east": (L2 + wall_t, 0, wall_t, L2),
        "wall_west": (-L2 - wall_t, 0, wall_t, L2),
    }.items():
        walls.append(f'    <geom name="{name}" type="box" pos="{_f(x, y, wall_h)}" '
                     f'size="{_f(hx, hy, wall_h)}" material="wall" friction="0.1 0.005 0.0001" '
                     f'contype="{_WALL}" conaffinity="0"/>')
    bt = border_in + border_t
    for name, (x, y, hx, hy) in {
        "border_north": (0, bt, bt + border_t, border_t),
        "border_south": (0, -bt, bt + border_t, border_t),
        "border_east": (bt, 0, border_t, bt - border_t),
        "border_west": (-bt, 0, border_t, bt - border_t),
    }.items():
        walls.append(f'    <geom name="{name}" type="box" pos="{_f(x, y, border_h)}" '
                     f'size="{_f(hx, hy, border_h)}" material="border" '
                     f'friction="0.1 0.005 0.0001" contype="{_BORDER}" conaffinity="0"/>')

    pad = ""
    if config.pad:
        px, py = config.pad_xy
        # A disc a hair above the floor so it renders; it has no contacts at all.
        pad = (f'    <geom name="pad" type="cylinder" pos="{_f(px, py, 0.001)}" '
               f'size="{_f(config.pad_radius, 0.001)}" material="pad" contype="0" '
               'conaffinity="0" mass="0"/>')

    blocks = []
    affinity = _BLOCK | _FIST | _FLOOR | _WALL | _BORDER
    for b in config.blocks:
        h = b.size / 2
        size = {"box": _f(h, h, h), "sphere": _f(h), "cylinder": _f(h, h)}[b.shape]
        r, g, bl, a = COLOURS[b.colour]
        blocks.append(
            f'    <body name="{b.colour}" pos="0 0 {h:.6g}">\n'
            f'      <freejoint name="{b.colour}_joint"/>\n'
            f'      <geom name="{b.colour}_geom" type="{b.shape}" size="{size}" '
            f'density="{b.density:.6g}" friction="{b.friction:.6g} 0.005 0.0001" '
            f'rgba="{_f(r, g, bl, a)}" contype="{_BLOCK}" conaffinity="{affinity}"/>\n'
            '    </body>')

    D, H = 0.95 * config.side, 1.2 * config.side     # angled camera: behind south, above
    n = math.hypot(D, H)
    return f"""<mujoco model="playroom">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{config.timestep:.6g}" integrator="{config.integrator}"
          solver="{config.solver}" iterations="{config.iterations}"
          ls_iterations="{config.ls_iterations}" cone="pyramidal">
    <flag {" ".join(f'{f}="disable"' for f in config.disable)}/>
  </option>
  <visual>
    <global offwidth="{max(config.render_width, 640)}"
            offheight="{max(config.render_height, 480)}"/>
    <quality shadowsize="2048"/>
    <headlight ambient="0.3 0.3 0.3" diffuse="0.3 0.3 0.3" specular="0.05 0.05 0.05"/>
  </visual>
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.55 0.65 0.8" rgb2="0.1 0.12 0.16"
             width="256" height="256"/>
    <texture name="checker" type="2d" builtin="checker" rgb1="0.62 0.6 0.57"
             rgb2="0.5 0.48 0.46" width="256" height="256"/>
    <material name="floor" texture="checker" texrepeat="{_f(config.side / 0.2, config.side / 0.2)}"
              reflectance="0.05"/>
    <material name="wall" rgba="0.45 0.36 0.28 1"/>
    <material name="border" rgba="0.9 0.9 0.9 0.25"/>
    <material name="pad" rgba="0.95 0.85 0.55 1" emission="0.15"/>
    <material name="fist" rgba="0.95 0.95 0.95 1" specular="0.4"/>
  </asset>
  <worldbody>
    <light name="sun" pos="0 0 {2 * config.side + 1:.6g}" dir="0 0 -1" directional="true"
           diffuse="0.5 0.5 0.5" castshadow="true"/>
    <camera name="top" pos="0 0 {cam_top:.6g}" xyaxes="1 0 0 0 1 0" fovy="45"/>
    <camera name="angled" pos="0 {-D:.6g} {H:.6g}" xyaxes="1 0 0 0 {H / n:.6g} {D / n:.6g}"
            fovy="45"/>
    <geom name="floor" type="plane" size="{_f(L2 + 0.3, L2 + 0.3, 0.05)}" material="floor"
          friction="0.5 0.005 0.0001" contype="{_FLOOR}" conaffinity="0"/>
{chr(10).join(walls)}
{pad}
    <body name="fist" pos="0 0 {fz:.6g}">
      <joint name="fist_x" type="slide" axis="1 0 0"/>
      <joint name="fist_y" type="slide" axis="0 1 0"/>
      <geom name="fist" type="sphere" size="{fr:.6g}" mass="{config.fist_mass:.6g}"
            material="fist" friction="0.1 0.005 0.0001" contype="{_FIST}" conaffinity="{_WALL}"/>
    </body>
{chr(10).join(blocks)}
  </worldbody>
  <actuator>
    <velocity name="fist_x" joint="fist_x" kv="{config.fist_kv:.6g}"
              ctrlrange="{_f(-config.max_speed, config.max_speed)}"
              forcerange="{_f(-config.fist_force, config.fist_force)}"/>
    <velocity name="fist_y" joint="fist_y" kv="{config.fist_kv:.6g}"
              ctrlrange="{_f(-config.max_speed, config.max_speed)}"
              forcerange="{_f(-config.fist_force, config.fist_force)}"/>
  </actuator>
</mujoco>
"""


class Scene:
    """A compiled playroom: `model`, `data` and named accessors to the state.

    Positions are read from `qpos`, which is current after `mj_step` (unlike `xpos`, which
    `mj_step` leaves at the previous state).
    """

    def __init__(self, config: SceneConfig):
        self.config = config
        self.xml = build_mjcf(config)
        self.model = mujoco.MjModel.from_xml_string(self.xml)
        self.data = mujoco.MjData(self.model)
        m = self.model
        jnt = lambda name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)  # noqa: E731
        self.fist_qpos = np.array([m.jnt_qposadr[jnt("fist_x")], m.jnt_qposadr[jnt("fist_y")]])
        self.fist_qvel = np.array([m.jnt_dofadr[jnt("fist_x")], m.jnt_dofadr[jnt("fist_y")]])
        # Free joint: qpos (x, y, z, qw, qx, qy, qz), qvel (vx, vy, vz, wx, wy, wz).
        self.block_qpos = {c: int(m.jnt_qposadr[jnt(f"{c}_joint")]) for c in config.colours}
        self.block_qvel = {c: int(m.jnt_dofadr[jnt(f"{c}_joint")]) for c in config.colours}
        self.pad_xy_array = np.array(config.pad_xy) if config.pad else None
        self.geom_names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, i) or ""
                           for i in range(m.ngeom)]

    # ---- reading ---------------------------------------------------------------------
    def fist_xy(self) -> np.ndarray:
        return self.data.qpos[self.fist_qpos].copy()

    def fist_velocity(self) -> np.ndarray:
        return self.data.qvel[self.fist_qvel].copy()

    def block_xy(self, colour: str) -> np.ndarray:
        a = self.block_qpos[colour]
        return self.data.qpos[a:a + 2].copy()

    def block_z(self, colour: str) -> float:
        return float(self.data.qpos[self.block_qpos[colour] + 2])

    def block_velocity(self, colour: str) -> np.ndarray:
        """Linear xy velocity (world frame) of a block."""
        a = self.block_qvel[colour]
        return self.data.qvel[a:a + 2].copy()

    def pad_xy(self) -> np.ndarray:
        if self.pad_xy_array is None:
            raise ValueError("this scene has no pad")
        return self.pad_xy_array.copy()

    def positions(self) -> dict[str, np.ndarray]:
        """Name -> xy for the fist, each block (by colour) and the pad."""
        out = {"fist": self.fist_xy()}
        for c in self.config.colours:
            out[c] = self.block_xy(c)
        if self.pad_xy_array is not None:
            out["pad"] = self.pad_xy()
        return out

    def contacts(self) -> list[tuple[str, str]]:
        """Geom-name pairs of the active contacts (as of the last forward pass)."""
        d = self.data
        return [(self.geom_names[d.contact.geom1[i]], self.geom_names[d.contact.geom2[i]])
                for i in range(d.ncon)]

    # ---- writing ---------------------------------------------------------------------
    def set_fist_xy(self, xy: Iterable[float]) -> None:
        x, y = xy
        self.data.qpos[self.fist_qpos] = (x, y)
        self.data.qvel[self.fist_qvel] = 0.0

    def set_block_xy(self, colour: str, xy: Iterable[float], yaw: float = 0.0) -> None:
        """Put a block at rest on the floor at xy with the given yaw."""
        x, y = xy
        a = self.block_qpos[colour]
        h = next(b.size for b in self.config.blocks if b.colour == colour) / 2
        self.data.qpos[a:a + 7] = (x, y, h, math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
        v = self.block_qvel[colour]
        self.data.qvel[v:v + 6] = 0.0

    def forward(self) -> None:
        mujoco.mj_forward(self.model, self.data)
