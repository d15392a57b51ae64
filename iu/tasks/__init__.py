"""The grounded task language (no MuJoCo): parse, evaluate, suites, compiled suites.

`parse("near(red, blue)")` gives a `Task`; `str(task)` is its canonical text and tasks are
equal (and hash) by that text, so `gather_to_pad` and its formula differ under `==` but are
`task.equivalent(...)`; `task.expand()` replaces named compounds by their formula.
`suite(kind, blocks, pad)` gives the paper's suites in SPEC's order and `compile_suite` turns a
list of tasks into one fast function of the scene's flat xy vector.
"""

from iu.tasks.compile import CompiledSuite, compile_suite
from iu.tasks.language import (
    COLOURS,
    NAMED_TASKS,
    PROPERTIES,
    PROPERTY_ALIASES,
    RELATIONS,
    SHAPES,
    Atom,
    Named,
    Relation,
    Task,
    TaskSyntaxError,
    define_relation,
    define_task,
    find_task,
    parse,
)
from iu.tasks.suites import BLOCK_COLOURS, PAIR_RELATIONS, SUITE_KINDS, scene_objects, suite

__all__ = [
    "parse",
    "Task",
    "Atom",
    "Named",
    "TaskSyntaxError",
    "suite",
    "SUITE_KINDS",
    "BLOCK_COLOURS",
    "PAIR_RELATIONS",
    "scene_objects",
    "compile_suite",
    "CompiledSuite",
    "RELATIONS",
    "Relation",
    "define_relation",
    "PROPERTIES",
    "PROPERTY_ALIASES",
    "COLOURS",
    "SHAPES",
    "NAMED_TASKS",
    "define_task",
    "find_task",
]
