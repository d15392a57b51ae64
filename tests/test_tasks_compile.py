"""Compiled suites equal `Task.evaluate` task by task, and fail clearly on bad input."""

import copy
import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from iu.tasks import CompiledSuite, compile_suite, parse, suite
from iu.tasks.suites import scene_objects


def reference(compiled, xy, properties=None):
    positions = {n: (xy[2 * i], xy[2 * i + 1]) for i, n in enumerate(compiled.objects)}
    return np.array(
        [t.evaluate(positions, properties, eps_near=compiled.eps_near, eps_far=compiled.eps_far)
         for t in compiled.tasks],
        np.float32,
    )


def samples(rng, n_objects, n=150):
    """Uniform positions, plus positions on a coarse grid so ties and eps boundaries occur."""
    uniform = rng.uniform(-0.4, 0.4, size=(n, 2 * n_objects))
    grid = rng.integers(-8, 9, size=(n, 2 * n_objects)) * 0.05
    return np.concatenate([uniform, grid])


SCENES = [(kind, blocks, pad) for kind in ("full", "pairs", "near-far", "pad")
          for blocks in (1, 2, 3) for pad in (False, True) if kind != "pad" or pad]


@pytest.mark.parametrize("kind, blocks, pad", SCENES)
def test_compiled_equals_evaluate_on_suites(kind, blocks, pad):
    tasks = suite(kind, blocks, pad)
    compiled = compile_suite(tasks, scene_objects(blocks, pad))
    assert compiled.task_names == tuple(str(t) for t in tasks) and len(compiled) == len(tasks)
    rng = np.random.default_rng(blocks * 10 + pad)
    for xy in samples(rng, len(compiled.objects)):
        out = compiled(xy)
        assert out.dtype == np.float32 and out.shape == (len(tasks),)
        np.testing.assert_array_equal(out, reference(compiled, xy.tolist()))
        np.testing.assert_array_equal(compiled(xy.tolist()), out)


def test_input_kinds_agree_and_results_are_fresh():
    compiled = compile_suite(suite("full", 3, True), scene_objects(3, True))
    xy = np.random.default_rng(0).uniform(-0.4, 0.4, 10)
    want = compiled(xy)
    for variant in (xy.tolist(), tuple(xy.tolist()), list(xy), xy.astype(np.float32).tolist()):
        got = compiled(variant)  # list(xy) holds NumPy scalars: the slower, converting path
        np.testing.assert_array_equal(got, reference(compiled, [float(v) for v in variant]))
    np.testing.assert_array_equal(compiled(xy.astype(np.float32)),
                                  reference(compiled, xy.astype(np.float32).tolist()))
    np.testing.assert_array_equal(compiled([int(v > 0) for v in xy]),
                                  reference(compiled, [float(v > 0) for v in xy]))
    a, b = compiled(xy), compiled(xy)
    a[:] = 7
    np.testing.assert_array_equal(b, want)  # each call returns its own writable array


def test_other_eps_and_custom_order():
    tasks = ["near(red, blue)", "far(blue, fist)", "gather_to_pad", "north(pad, green)"]
    objects = ["pad", "green", "fist", "blue", "red"]  # any order
    compiled = compile_suite(tasks, objects, eps_near=0.3, eps_far=0.2)
    assert compiled.eps_near == 0.3 and compiled.eps_far == 0.2
    for xy in samples(np.random.default_rng(1), 5, 100):
        np.testing.assert_array_equal(compiled(xy), reference(compiled, xy.tolist()))


def test_shared_subexpressions_and_no_lookup_in_source():
    compiled = compile_suite(suite("full", 3, True), scene_objects(3, True))
    src = compiled.source
    assert src.count("dx = x1 - x4") == 1  # d(red, pad) computed once for 4 uses
    assert "near" not in src and "red" not in src  # no names at call time
    assert isinstance(compiled, CompiledSuite)


PROPS = ["red", "blue", "cube", "sphere"]


@st.composite
def property_scenes(draw):
    n = draw(st.integers(1, 6))
    objects = [f"o{i}" for i in range(n)]
    properties = {o: draw(st.sets(st.sampled_from(PROPS), max_size=3)) for o in objects}
    terms = []
    for _ in range(draw(st.integers(1, 3))):
        rel = draw(st.sampled_from(["north", "south", "east", "west", "near", "far"]))
        a, b = ("+".join(draw(st.sets(st.sampled_from(PROPS), min_size=1, max_size=2)))
                for _ in range(2))
        terms.append(f"{rel}({a}, {b})")
    tasks = [" & ".join(terms), terms[0]]
    coords = draw(st.lists(st.integers(-6, 6), min_size=2 * n, max_size=2 * n))
    return objects, properties, tasks, [c * 0.05 for c in coords]


@settings(max_examples=150, deadline=None)
@given(property_scenes())
def test_compiled_property_selections_equal_evaluate(scene):
    objects, properties, tasks, xy = scene
    positions = {o: (xy[2 * i], xy[2 * i + 1]) for i, o in enumerate(objects)}
    try:
        want = [parse(t).evaluate(positions, properties) for t in tasks]
    except ValueError:
        with pytest.raises(ValueError, match="no object in the scene"):
            compile_suite(tasks, objects, properties)
        return
    got = compile_suite(tasks, objects, properties)(xy)
    np.testing.assert_array_equal(got, np.array(want, np.float32))


def test_large_counts_take_the_array_path():
    objects = [f"r{i}" for i in range(6)]
    properties = {o: ["red"] for o in objects}
    tasks = ["near(red, red) & near(red, red)", "near(red, red)"]
    compiled = compile_suite(tasks, objects, properties)
    assert "_array((" in compiled.source  # 30 * 30 pairs can exceed a byte
    xy = [0.0] * 12
    np.testing.assert_array_equal(compiled(xy), [900.0, 30.0])
    np.testing.assert_array_equal(compiled(np.zeros(12)), [900.0, 30.0])


def test_impossible_pair_is_zero_not_an_error():
    compiled = compile_suite(["near(red, red)", "near(fist, fist) & near(red, fist)"],
                             ["fist", "red"])
    np.testing.assert_array_equal(compiled([0.0, 0.0, 0.0, 0.0]), [0.0, 0.0])


@pytest.mark.parametrize(
    "tasks, objects, properties, match",
    [
        (["near(red, green)"], ["fist", "red", "blue"], None,
         r"task 'near\(red, green\)'.*property 'green'"),
        (["gather_to_pad"], ["fist", "red", "blue", "green"], None,
         r"task 'gather_to_pad'.*property 'pad'"),
        (suite("full", 3, True), ["fist", "red", "blue"], None, "north\\(fist, green\\)"),
        (["near(red, blue)"], "red blue", None, "objects must be a sequence"),
        (["near(red, blue)"], ["red", "red", "blue"], None, "distinct"),
        (["near(red, blue)"], [], None, "empty"),
        (["near(red, blue)"], ["red", 3], None, "must be strings"),
        (["near(red blue)"], ["red", "blue"], None, "expected ','"),
        ([3], ["red", "blue"], None, "must be a string or Task"),
        (5, ["red", "blue"], None, "tasks must be a list"),
        (["near(red, blue)"], ["red", "blue"], {"red": ["red"]}, "no entry for object 'blue'"),
    ],
)
def test_compile_errors(tasks, objects, properties, match):
    with pytest.raises(ValueError, match=match):
        compile_suite(tasks, objects, properties)


def test_compile_bad_eps():
    with pytest.raises(ValueError, match="eps_far"):
        compile_suite(["far(red, blue)"], ["red", "blue"], eps_far=float("inf"))


@pytest.mark.parametrize(
    "xy", [[0.0, 1.0], [0.0] * 8, np.zeros((3, 2)), np.zeros((6, 1)), "abcdef", None, 3.0,
           ["a"] * 6, np.array(["a"] * 6), [[0.0, 0.0]] * 3, []],
)
def test_call_errors(xy):
    compiled = compile_suite(["near(red, blue)"], ["fist", "red", "blue"])
    with pytest.raises(ValueError, match="expects a flat sequence of 6 numbers"):
        compiled(xy)


def test_pickle_copy_and_empty():
    compiled = compile_suite(["near(red+cube, blue)", "gather_to_pad"],
                             ["red", "blue", "green", "pad"],
                             {"red": ["red", "box"], "blue": ["blue"], "green": ["green"],
                              "pad": ["goal"]}, eps_near=0.2)
    xy = [0.0, 0.0, 0.1, 0.1, 0.05, 0.0, 0.0, 0.1]
    for clone in (pickle.loads(pickle.dumps(compiled)), copy.deepcopy(compiled)):
        assert clone.task_names == compiled.task_names and clone.eps_near == 0.2
        np.testing.assert_array_equal(clone(xy), compiled(xy))
    np.testing.assert_array_equal(compiled(xy), [1.0, 1.0])
    empty = compile_suite([], ["red"])
    assert empty([0.0, 0.0]).shape == (0,) and empty.task_names == ()


def test_single_task_and_nan():
    compiled = compile_suite("near(red, blue)", ["red", "blue"])
    assert compiled.task_names == ("near(red, blue)",)
    np.testing.assert_array_equal(compiled([np.nan, 0.0, 0.0, 0.0]), [0.0])


def test_compiled_43_tasks_are_straight_line_code():
    """No per-task dispatch at call time: one function without loops, each distance computed once.
    (Its speed is measured by bench/env_speed.py, not by a timed test.)"""
    import ast
    import re

    compiled = compile_suite(suite("full", 3, True), scene_objects(3, True))
    tree = ast.parse(compiled.source)
    loops = (ast.For, ast.While, ast.ListComp, ast.GeneratorExp, ast.comprehension)
    assert not any(isinstance(node, loops) for node in ast.walk(tree))
    assigned = [t.id for node in ast.walk(tree) if isinstance(node, ast.Assign)
                for t in node.targets if isinstance(t, ast.Name) and re.fullmatch(r"d\d+_\d+", t.id)]
    assert len(assigned) == len(set(assigned)) == 9  # the pairs the 43 tasks use, once each
