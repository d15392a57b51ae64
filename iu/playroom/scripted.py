"""A scripted pusher: what a simple controller that reads the true positions attains.

It is the upper reference of the intentional-task figures: not an agent (it reads
`positions()`, not the observation, and knows the task's geometry), but a level that shows
what is physically attainable in the same test episodes.

It solves tasks that are conjunctions of `near(block, block)` and `near(block, pad)`:
- `near(a, b)` for blocks a, b: push a towards b, stop once they are near;
- `near(block, pad)`: push the block onto the pad's centre;
- several blocks at the pad (`gather_to_pad`): push them one by one into slots packed against
  the border's corner nearest the pad, deepest slot first.

Pushing: the fist goes to the point behind the block on the line from the target through the
block (around the block, if the straight way would knock it), then drives through it towards
the target, steering back onto that line.
"""

from __future__ import annotations

import math

import numpy as np

from iu.tasks import parse

BEHIND = 0.03   # m: gap between the fist's surface and the block's when lining up a push
ON_LINE = 0.03  # m: how far off the push line the fist may be and still push
DONE = 0.02     # m: a block this close to its slot is in it


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.hypot(*v))
    return v / n if n > 1e-9 else np.zeros(2)


class ScriptedPusher:
    """`act(positions) -> action` for one task in one scene (a `PlayroomEnv`'s config).

    Stateless: the action depends only on the current positions, so one controller serves any
    number of episodes side by side. A task it cannot solve raises ValueError naming it."""

    def __init__(self, task: str, scene):
        self.task = parse(task)
        self.scene = scene
        colours = set(scene.colours)
        pairs, to_pad = [], []
        for atom in self.task.atoms:
            a, b = atom.a, atom.b
            ok = atom.relation == "near" and len(a) == 1 and len(b) == 1 and a[0] in colours
            if ok and b[0] == "pad" and scene.pad:
                to_pad.append(a[0])
            elif ok and b[0] in colours and b[0] != a[0]:
                pairs.append((a[0], b[0]))
            else:
                raise ValueError(f"the scripted pusher solves near(block, block) and near(block, pad) "
                                 f"and their conjunctions; not {self.task} (its term {atom})")
        if pairs and to_pad:
            raise ValueError(f"the scripted pusher does not mix block-block and block-pad terms: {self.task}")
        if len(pairs) > 1:
            raise ValueError(f"the scripted pusher solves one near(block, block) term, not {self.task}")
        self.pair = pairs[0] if pairs else None
        self.to_pad = sorted(set(to_pad), key=scene.colours.index)
        self.reach = scene.eps_near - 0.02  # push until this close: inside near, with a margin
        self.block_half = max(b.half for b in scene.blocks)
        self.block_radius = max(b.radius_xy for b in scene.blocks)
        self.fist_limit = scene.half_side - scene.fist_radius
        self.gain = 1.0 / (scene.max_speed * scene.control_dt)  # a full-speed step covers this distance
        self.slots = self._slots()

    def _slots(self) -> list[np.ndarray]:
        """Targets of the blocks that go to the pad: the pad's centre for one block; for more,
        places packed into the border's corner nearest the pad, deepest first."""
        if len(self.to_pad) <= 1:
            return [np.array(self.scene.pad_xy)]
        lim = self.scene.block_limit
        px, py = self.scene.pad_xy
        sx, sy = math.copysign(1.0, px or 1.0), math.copysign(1.0, py or 1.0)
        corner = np.array([sx * lim, sy * lim])
        step = 2 * self.block_half + 0.005
        offsets = [(0, 0), (0, 1), (1, 0), (1, 1), (0, 2), (2, 0)]
        return [corner - np.array([sx * i * step, sy * j * step]) for i, j in offsets[:len(self.to_pad)]]

    # ------------------------------------------------------------------ acting

    def act(self, pos: dict[str, np.ndarray]) -> np.ndarray:
        """The action (2,), in [-1, 1], for the scene's current positions."""
        fist = np.asarray(pos["fist"], dtype=float)
        if self.pair is not None:
            a, b = self.pair
            pa, pb = np.asarray(pos[a], float), np.asarray(pos[b], float)
            if np.hypot(*(pa - pb)) < self.reach:
                return np.zeros(2, np.float32)
            return self._push(fist, pa, pb, stop_at=self.reach)
        if len(self.to_pad) == 1:
            p = np.asarray(pos[self.to_pad[0]], float)
            if np.hypot(*(p - self.slots[0])) < DONE:
                return np.zeros(2, np.float32)
            return self._push(fist, p, self.slots[0], stop_at=0.0)
        # Several blocks: each block near the pad stays; the free block nearest the pad goes to
        # the free slot nearest it (a slot is taken when a block is in it).
        pad = np.array(self.scene.pad_xy)
        blocks = {c: np.asarray(pos[c], float) for c in self.to_pad}
        free = [c for c in self.to_pad if np.hypot(*(blocks[c] - pad)) >= self.reach - 0.01]
        if not free:
            return np.zeros(2, np.float32)
        taken = [b for c, b in blocks.items() if c not in free]
        slots = [q for q in self.slots if all(np.hypot(*(q - b)) > self.block_half for b in taken)] or self.slots
        colour = min(free, key=lambda c: np.hypot(*(blocks[c] - pad)))
        slot = min(slots, key=lambda q: (np.hypot(*(q - pad)) > 0.1, np.hypot(*(q - blocks[colour]))))
        return self._push(fist, blocks[colour], slot, stop_at=0.0)

    def _push(self, fist, block, target, stop_at: float) -> np.ndarray:
        """Drive `block` towards `target` (until `stop_at` from it) with the fist."""
        u = _unit(target - block)
        if not u.any():
            return np.zeros(2, np.float32)
        contact = self.block_half + self.scene.fist_radius
        behind = block - u * (contact + BEHIND)
        behind = np.clip(behind, -self.fist_limit, self.fist_limit)
        rel = fist - block
        along, across = float(rel @ u), float(rel[0] * u[1] - rel[1] * u[0])
        if along < -contact + 0.01 and abs(across) < ON_LINE:
            # Lined up behind the block: push through it towards the target, steering back onto
            # the line, slowing down as the block nears the target.
            remaining = float(np.hypot(*(target - block))) - stop_at
            speed = min(1.0, max(0.3, remaining * self.gain / 3))
            steer = np.array([u[1], -u[0]]) * across * self.gain * 0.5
            return self._velocity(u * speed - steer)
        return self._velocity(self._towards(fist, behind, block, u) - fist, full=True)

    def _towards(self, fist, behind, block, u) -> np.ndarray:
        """Where to go next on the way to `behind` without knocking the block: straight there if
        the way is clear, else along a circle around the block, the shorter way round."""
        clearance = self.block_radius + self.scene.fist_radius + 0.01
        if _segment_distance(fist, behind, block) >= clearance:
            return behind
        rel = fist - block
        here, there = math.atan2(rel[1], rel[0]), math.atan2(-u[1], -u[0])
        turn = (there - here + math.pi) % (2 * math.pi) - math.pi
        if abs(turn) < 0.4:
            return behind
        angle = here + math.copysign(min(abs(turn), 0.6), turn)
        radius = clearance + 0.02
        waypoint = block + radius * np.array([math.cos(angle), math.sin(angle)])
        return np.clip(waypoint, -self.fist_limit, self.fist_limit)

    def _velocity(self, v: np.ndarray, full: bool = False) -> np.ndarray:
        """An action from a desired displacement (full: a displacement to cover at full speed)."""
        a = v * self.gain if full else v
        n = float(np.hypot(*a))
        if n > 1.0:
            a = a / n
        return a.astype(np.float32)


def _segment_distance(p: np.ndarray, q: np.ndarray, x: np.ndarray) -> float:
    """Distance from point x to the segment p-q."""
    d = q - p
    t = 0.0 if not d.any() else float(np.clip((x - p) @ d / (d @ d), 0.0, 1.0))
    return float(np.hypot(*(p + t * d - x)))


def scripted_act(evaluator, task: str):
    """An `act(obs, heads)` for `evaluator` (an `iu.experiments.evaluate.Evaluator`) that moves
    every test environment with the scripted pusher of `task`, whatever head a slot has."""
    pusher = ScriptedPusher(task, evaluator.envs[0].config)

    def act(obs: np.ndarray, heads: np.ndarray) -> np.ndarray:
        return np.stack([pusher.act(env.positions()) for env in evaluator.envs])

    return act
