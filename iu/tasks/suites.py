"""The paper's task suites (SPEC 2), in SPEC's exact order."""

from __future__ import annotations

from itertools import combinations

from iu.tasks.language import Task, parse

__all__ = ["BLOCK_COLOURS", "PAIR_RELATIONS", "SUITE_KINDS", "suite", "scene_objects"]

# Blocks take these colours in this order (SPEC 1); more colours would allow more blocks.
BLOCK_COLOURS: tuple[str, ...] = ("red", "blue", "green")
# The paper's order within a pair (section 5.1).
PAIR_RELATIONS: tuple[str, ...] = ("north", "south", "east", "west", "near", "far")
SUITE_KINDS: tuple[str, ...] = ("full", "pairs", "near-far", "pad")


def scene_objects(blocks: int = 2, pad: bool = False) -> tuple[str, ...]:
    """The scene's object names in SPEC order: fist, the blocks, then the pad."""
    _check_blocks(blocks)
    return ("fist", *BLOCK_COLOURS[:blocks]) + (("pad",) if pad else ())


def _check_blocks(blocks) -> None:
    if isinstance(blocks, bool) or not isinstance(blocks, int) or not (
        1 <= blocks <= len(BLOCK_COLOURS)
    ):
        raise ValueError(
            f"blocks must be an integer from 1 to {len(BLOCK_COLOURS)} "
            f"(colours {', '.join(BLOCK_COLOURS)}), got {blocks!r}"
        )


def _pairs(blocks: int, relations) -> list[Task]:
    objects = ("fist", *BLOCK_COLOURS[:blocks])
    # Pair-major; `combinations` yields (fist, red), (fist, blue), ..., (blue, green).
    return [parse(f"{rel}({a}, {b})") for a, b in combinations(objects, 2) for rel in relations]


def _pad(blocks: int) -> list[Task]:
    colours = BLOCK_COLOURS[:blocks]
    tasks = []
    # Every non-empty set of blocks at the pad, smaller sets first.
    for size in range(1, blocks + 1):
        for subset in combinations(colours, size):
            task = parse(" & ".join(f"near({c}, pad)" for c in subset))
            if size == blocks == len(BLOCK_COLOURS):
                task = parse("gather_to_pad")  # the paper's name for all three at the pad
            if task not in tasks:  # with one block, "all" is the single task again
                tasks.append(task)
    return tasks


def suite(kind: str = "full", blocks: int = 2, pad: bool = False) -> list[Task]:
    """The tasks of a suite kind for a scene, in SPEC's order.

    `full`: `pairs`, then the pad tasks when `pad`; `pairs`: the 6 relations for every pair
    of fist and blocks; `near-far`: only near and far; `pad`: the blocks at the pad (implies
    a pad whatever `pad` says).
    """
    if not isinstance(kind, str) or kind not in SUITE_KINDS:
        raise ValueError(f"unknown suite kind {kind!r}; known: {', '.join(SUITE_KINDS)}")
    _check_blocks(blocks)
    if pad not in (True, False):
        raise ValueError(f"pad must be True or False, got {pad!r}")
    if kind == "pairs":
        return _pairs(blocks, PAIR_RELATIONS)
    if kind == "near-far":
        return _pairs(blocks, ("near", "far"))
    if kind == "pad":
        return _pad(blocks)
    return _pairs(blocks, PAIR_RELATIONS) + (_pad(blocks) if pad else [])
