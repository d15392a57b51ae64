"""The task language: semantics, suites, parse/print, errors (SPEC 2 and 5)."""

import pickle
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from iu.tasks import (
    NAMED_TASKS,
    PROPERTIES,
    PROPERTY_ALIASES,
    RELATIONS,
    SUITE_KINDS,
    Task,
    TaskSyntaxError,
    define_relation,
    define_task,
    find_task,
    parse,
    suite,
)

# ---------------------------------------------------------------------------------------------
# Relation semantics on hand-placed positions


def ev(text, positions, properties=None, **kw):
    return parse(text).evaluate(positions, properties, **kw)


def test_near_boundary_is_strict():
    assert ev("near(red, blue)", {"red": (0.0, 0.0), "blue": (0.1, 0.0)}) == 1.0
    assert ev("near(red, blue)", {"red": (0.0, 0.0), "blue": (0.15, 0.0)}) == 0.0  # d == eps
    assert ev("near(red, blue)", {"red": (0.0, 0.0), "blue": (0.0, -0.1499)}) == 1.0
    assert ev("near(red, blue)", {"red": (0, 0), "blue": (0.2, 0)}, eps_near=0.25) == 1.0


def test_far_boundary_is_strict():
    assert ev("far(red, blue)", {"red": (0.0, 0.0), "blue": (0.4, 0.0)}) == 0.0  # d == eps
    assert ev("far(red, blue)", {"red": (0.0, 0.0), "blue": (0.0, 0.41)}) == 1.0
    assert ev("far(red, blue)", {"red": (0.0, 0.0), "blue": (0.3, 0.3)}) == 1.0  # 0.42
    assert ev("far(red, blue)", {"red": (0.0, 0.0), "blue": (0.2, 0.2)}) == 0.0
    # Neither near nor far in between.
    pos = {"red": (0.0, 0.0), "blue": (0.2, 0.0)}
    assert ev("near(red, blue)", pos) == ev("far(red, blue)", pos) == 0.0


def test_distance_is_in_xy_between_centres():
    # Diagonal 0.1 * sqrt(2) ~ 0.141 < 0.15.
    assert ev("near(red, blue)", {"red": (0.3, 0.3), "blue": (0.4, 0.4)}) == 1.0
    assert ev("near(red, blue)", {"red": (0.3, 0.3), "blue": (0.41, 0.41)}) == 0.0


def test_directions_and_strictness():
    pos = {"fist": (0.0, 0.0), "red": (0.1, 0.2)}
    assert ev("north(red, fist)", pos) == 1.0
    assert ev("north(fist, red)", pos) == 0.0
    assert ev("south(fist, red)", pos) == 1.0
    assert ev("east(red, fist)", pos) == 1.0
    assert ev("west(fist, red)", pos) == 1.0
    assert ev("west(red, fist)", pos) == 0.0
    tie = {"fist": (0.0, 0.3), "red": (0.0, 0.3)}
    for rel in ("north", "south", "east", "west"):
        assert ev(f"{rel}(fist, red)", tie) == 0.0
        assert ev(f"{rel}(red, fist)", tie) == 0.0


def test_conjunction_is_a_product():
    pos = {"red": (0.0, 0.0), "blue": (0.1, 0.0), "pad": (0.05, 0.05)}
    assert ev("near(red, pad) & near(blue, pad)", pos) == 1.0
    assert ev("near(red, pad) & far(blue, pad)", pos) == 0.0
    assert ev("near(red, pad) & east(blue, red) & north(pad, red)", pos) == 1.0


def test_gather_to_pad_and_its_formula():
    pad = (0.2, 0.2)
    at = {"red": (0.25, 0.2), "blue": (0.2, 0.25), "green": (0.15, 0.15), "pad": pad}
    assert ev("gather_to_pad", at) == 1.0
    off = dict(at, green=(-0.2, 0.0))
    assert ev("gather_to_pad", off) == 0.0
    formula = "near(red, pad) & near(blue, pad) & near(green, pad)"
    for pos in (at, off):
        assert ev(formula, pos) == ev("gather_to_pad", pos)


def test_property_selected_sum_over_ordered_distinct_pairs():
    props = {"r1": ["red"], "r2": ["red"], "b": ["blue"]}
    pos = {"r1": (0.0, 0.0), "r2": (0.1, 0.0), "b": (0.05, 0.05)}
    assert ev("near(red, blue)", pos, props) == 2.0
    assert ev("near(blue, red)", pos, props) == 2.0
    # Ordered pairs of distinct objects: (r1, r2) and (r2, r1).
    assert ev("near(red, red)", pos, props) == 2.0
    one = {"red": (0.0, 0.0), "blue": (1.0, 1.0)}
    assert ev("near(red, red)", one) == 0.0  # never an object with itself
    assert ev("near(red, blue) & near(red, red)", pos, props) == 4.0


def test_combined_properties_select_objects_having_all():
    props = {"a": ["red", "cube"], "b": ["red", "sphere"], "c": ["blue", "box"]}
    pos = {"a": (0.0, 0.0), "b": (0.05, 0.0), "c": (0.1, 0.0)}
    assert ev("near(red+cube, red)", pos, props) == 1.0  # (a, b); (a, a) excluded
    assert ev("near(red, cube)", pos, props) == 3.0  # (a, c), (b, a), (b, c)
    assert ev("east(cube, red+sphere)", pos, props) == 1.0  # c east of b
    assert ev("north(cube, red)", pos, props) == 0.0


def test_objects_are_those_that_the_terms_select():
    props = {"fist": ["fist"], "a": ["red", "cube"], "b": ["red", "sphere"], "c": ["blue", "cube"], "pad": ["pad"]}
    names = ["fist", "a", "b", "c", "pad"]
    assert parse("near(red+cube, blue)").objects(names, props) == ["a", "c"]
    assert parse("far(fist, red) & near(cube, pad)").objects(names, props) == ["fist", "a", "b", "c", "pad"]
    assert parse("gather_to_pad").objects(["fist", "red", "blue", "green", "pad"]) == ["red", "blue", "green", "pad"]
    with pytest.raises(ValueError, match="no object in the scene has property 'green'"):
        parse("near(green, pad)").objects(names, props)


def test_default_properties_are_object_names_and_aliases():
    pos = {"fist": (0.0, 0.0), "goal": (0.05, 0.0)}
    assert ev("near(fist, pad)", pos) == 1.0
    assert ev("near(fist, goal)", pos) == 1.0
    assert ev("near(fist, goal)", {"fist": (0, 0), "pad": (0, 0.1)}) == 1.0


def test_evaluate_accepts_numpy_positions():
    pos = {"red": np.array([0.0, 0.0], np.float32), "blue": np.array([0.1, 0.0])}
    assert ev("near(red, blue)", pos) == 1.0
    assert isinstance(ev("near(red, blue)", pos), float)


@pytest.mark.parametrize(
    "positions, properties, match",
    [
        ({"red": (0, 0)}, None, "no object in the scene has property 'blue'"),
        ({"red": (0, 0), "blue": (0, 0, 0)}, None, "position of 'blue' must be two numbers"),
        ({"red": (0, 0), "blue": "ab"}, None, "position of 'blue'"),
        ({"red": (0, 0), "blue": 3}, None, "position of 'blue'"),
        ({"red": (0, 0), "blue": (np.nan, 0)}, None, "not finite"),
        ([(0, 0)], None, "positions must map"),
        ({"red": (0, 0), "blue": (1, 1)}, {"red": ["red"]}, "no entry for object 'blue'"),
        ({"red": (0, 0), "blue": (1, 1)}, {"red": "red", "blue": "blue"}, "the string"),
        ({"red": (0, 0), "blue": (1, 1)}, {"red": [1], "blue": ["blue"]}, "must be strings"),
        ({"red": (0, 0), "blue": (1, 1)}, ["red"], "properties must map"),
    ],
)
def test_evaluate_errors(positions, properties, match):
    with pytest.raises(ValueError, match=match):
        parse("near(red, blue)").evaluate(positions, properties)


def test_evaluate_missing_combination_and_bad_eps():
    props = {"a": ["red"], "b": ["cube"]}
    with pytest.raises(ValueError, match="all of the properties 'red\\+cube'"):
        ev("near(red+cube, cube)", {"a": (0, 0), "b": (0, 0)}, props)
    for bad in (-0.1, float("nan"), "x", None):
        with pytest.raises(ValueError, match="eps_near"):
            ev("near(red, blue)", {"red": (0, 0), "blue": (0, 0)}, eps_near=bad)


# ---------------------------------------------------------------------------------------------
# Suites

PAIRS2 = [("fist", "red"), ("fist", "blue"), ("red", "blue")]
PAIRS3 = [("fist", "red"), ("fist", "blue"), ("fist", "green"),
          ("red", "blue"), ("red", "green"), ("blue", "green")]
RELS = ["north", "south", "east", "west", "near", "far"]
PAD3 = [
    "near(red, pad)", "near(blue, pad)", "near(green, pad)",
    "near(red, pad) & near(blue, pad)", "near(red, pad) & near(green, pad)",
    "near(blue, pad) & near(green, pad)", "gather_to_pad",
]


def names(tasks):
    return [str(t) for t in tasks]


def test_full_43_in_spec_order():
    expected = [f"{r}({a}, {b})" for a, b in PAIRS3 for r in RELS] + PAD3
    got = names(suite("full", blocks=3, pad=True))
    assert got == expected
    assert len(got) == 43 == len(set(got))
    assert got[:7] == ["north(fist, red)", "south(fist, red)", "east(fist, red)",
                       "west(fist, red)", "near(fist, red)", "far(fist, red)",
                       "north(fist, blue)"]
    assert got[34:37] == ["near(blue, green)", "far(blue, green)", "near(red, pad)"]
    assert got[-1] == "gather_to_pad"


def test_pairs_and_near_far():
    assert names(suite("pairs", 2)) == [f"{r}({a}, {b})" for a, b in PAIRS2 for r in RELS]
    assert names(suite("full", 2)) == names(suite("pairs", 2))
    assert names(suite("pairs", 3)) == [f"{r}({a}, {b})" for a, b in PAIRS3 for r in RELS]
    assert names(suite("near-far", 2)) == [
        "near(fist, red)", "far(fist, red)", "near(fist, blue)", "far(fist, blue)",
        "near(red, blue)", "far(red, blue)",
    ]
    nf3 = names(suite("near-far", 3))
    assert len(nf3) == 12 and nf3[:2] == ["near(fist, red)", "far(fist, red)"]
    assert nf3[-2:] == ["near(blue, green)", "far(blue, green)"]
    assert names(suite("pairs", 3, pad=True)) == names(suite("pairs", 3))  # no pad pairs


def test_pad_suites():
    assert names(suite("pad", 3, pad=True)) == PAD3
    assert names(suite("pad", 2, pad=True)) == [
        "near(red, pad)", "near(blue, pad)", "near(red, pad) & near(blue, pad)",
    ]
    assert names(suite("pad", 1)) == ["near(red, pad)"]
    assert len(suite("full", 2, pad=True)) == 21
    assert suite()[0] == parse("north(fist, red)") and len(suite()) == 18


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"kind": "all"}, "unknown suite kind 'all'"),
        ({"kind": 3}, "unknown suite kind"),
        ({"blocks": 0}, "blocks must be"),
        ({"blocks": 4}, "blocks must be"),
        ({"blocks": 2.0}, "blocks must be"),
        ({"blocks": True}, "blocks must be"),
        ({"pad": "yes"}, "pad must be"),
    ],
)
def test_suite_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        suite(**kwargs)


def test_suite_kinds_constant():
    assert SUITE_KINDS == ("full", "pairs", "near-far", "pad")


# ---------------------------------------------------------------------------------------------
# Parse and print


def test_canonical_text_and_equality():
    t = parse("  near(  red,blue )&far (fist ,  green)")
    assert str(t) == "near(red, blue) & far(fist, green)"
    assert t == parse(str(t)) and hash(t) == hash(parse(str(t)))
    assert str(parse("near(cube+red, goal)")) == "near(red+cube, pad)"
    assert parse("near(red+box+red, pad)") == parse("near(cube + red, goal)")
    assert repr(parse("near(red, blue)")) == "Task('near(red, blue)')"
    assert parse(t) is t
    assert t != "near(red, blue) & far(fist, green)"  # a Task is not its string


def test_named_compound_equality_and_expansion():
    g = parse("gather_to_pad")
    formula = "near(red, pad) & near(blue, pad) & near(green, pad)"
    assert str(g) == "gather_to_pad"
    assert g != parse(formula)  # equality is by canonical text
    assert g.expand() == parse(formula)
    assert g.equivalent(formula) and parse(formula).equivalent(g)
    assert g.equivalent("near(green, pad) & near(red, pad) & near(blue, pad)")  # & commutes
    assert not g.equivalent("near(red, pad) & near(blue, pad)")
    assert str(NAMED_TASKS["gather_to_pad"]) == formula
    assert str(parse("gather_to_pad & north(fist, red)")) == "gather_to_pad & north(fist, red)"
    assert (parse("near(red, pad)") & parse("far(fist, blue)")) == parse(
        "near(red, pad) & far(fist, blue)"
    )


def test_find_task_matches_either_spelling():
    tasks = suite("full", 3, pad=True)
    assert find_task(tasks, "gather_to_pad") == 42
    assert find_task(tasks, "near(red, pad) & near(blue, pad) & near(green, pad)") == 42
    assert find_task(tasks, "near(red,blue)") == 22
    assert find_task(suite("pad", 2, pad=True), "near(blue, pad) & near(red, pad)") == 2
    with pytest.raises(ValueError, match="is not among"):
        find_task(tasks, "near(fist, pad)")


def test_pickle_round_trip():
    t = parse("gather_to_pad & near(red+cube, fist)")
    assert pickle.loads(pickle.dumps(t)) == t


@pytest.mark.parametrize(
    "text, position, match",
    [
        ("near(red blue)", 9, r"^expected ',' at position 9 in 'near\(red blue\)'$"),
        ("near(red, blue", 14, r"expected '\)' at position 14 \(end of input\)"),
        ("", 0, "expected a relation or a named task at position 0"),
        ("   ", 3, "expected a relation or a named task at position 3"),
        ("nearr(red, blue)", 0, "unknown relation 'nearr' at position 0 .*known: north"),
        ("near(pink, blue)", 5, "unknown property 'pink' at position 5 .*known: .*red"),
        ("near", 4, "expected '\\(' after relation 'near' at position 4"),
        ("gather", 0, "unknown task 'gather' at position 0 .*gather_to_pad"),
        ("near(red, blue) &", 17, "expected a relation or a named task at position 17"),
        ("near(red, blue) x", 16, "expected '&' or end of input at position 16"),
        ("near(red+, blue)", 9, "expected a property name at position 9"),
        ("near(red, blue))", 15, "expected '&' or end of input at position 15"),
        ("Near(red, blue)", 0, "unknown relation 'Near'"),
        ("near(red, blue) && far(red, blue)", 17, "expected a relation or a named task"),
        ("near(red, blue, fist)", 14, r"expected '\)' at position 14"),
        ("near(réd, blue)", 5, "unknown property 'réd' at position 5"),
        ("gather_to_pad(red, blue)", 0, "unknown relation 'gather_to_pad'"),
    ],
)
def test_parse_errors(text, position, match):
    with pytest.raises(TaskSyntaxError, match=match) as info:
        parse(text)
    assert info.value.position == position
    assert isinstance(info.value, ValueError)


@pytest.mark.parametrize("bad", [None, 3, b"near(red, blue)", ["near(red, blue)"]])
def test_parse_non_string(bad):
    with pytest.raises(ValueError, match="must be a string or Task"):
        parse(bad)


# Hypothesis: generated well-formed tasks with any spacing parse to the intended task.

BUILTIN_RELATIONS = ["north", "south", "east", "west", "near", "far"]
VOCABULARY = sorted(PROPERTIES | set(PROPERTY_ALIASES))
space = st.text(alphabet=" \t\n", max_size=2)


@st.composite
def task_texts(draw):
    """(text with random spacing, list of expected terms as (rel, set, set) or name)."""
    pieces, terms = [], []
    for _ in range(draw(st.integers(1, 3))):
        if draw(st.integers(0, 5)) == 0:
            pieces.append(draw(space) + "gather_to_pad" + draw(space))
            terms.append("gather_to_pad")
            continue
        rel = draw(st.sampled_from(BUILTIN_RELATIONS))
        args, sets = [], []
        for _ in range(2):
            props = draw(st.lists(st.sampled_from(VOCABULARY), min_size=1, max_size=3))
            args.append((draw(space) + "+" + draw(space)).join(props))
            sets.append({PROPERTY_ALIASES.get(p, p) for p in props})
        s = [draw(space) for _ in range(6)]
        pieces.append(f"{s[0]}{rel}{s[1]}({s[2]}{args[0]}{s[3]},{s[4]}{args[1]}{s[5]})")
        terms.append((rel, *sets))
    return "&".join(pieces) + draw(space), terms


TERM = r"\w+(\(\w+(\+\w+)*, \w+(\+\w+)*\))?"
CANONICAL = re.compile(f"{TERM}( & {TERM})*")


@settings(max_examples=300, deadline=None)
@given(task_texts())
def test_generated_tasks_parse_and_round_trip(case):
    text, terms = case
    task = parse(text)
    assert CANONICAL.fullmatch(str(task))
    assert parse(str(task)) == task and str(parse(str(task))) == str(task)
    assert len(task.terms) == len(terms)
    for term, want in zip(task.terms, terms):
        if want == "gather_to_pad":
            assert str(term) == "gather_to_pad"
        else:
            assert (term.relation, set(term.a), set(term.b)) == want


@settings(max_examples=400, deadline=None)
@given(
    task_texts(),
    st.lists(
        st.tuples(
            st.booleans(),
            st.integers(0, 200),
            st.sampled_from(list("(),+& _\t0aedrnx") + ["é", "\x00", "\u2028", "near", "red"]),
        ),
        min_size=1,
        max_size=4,
    ),
)
def test_mangled_strings_parse_or_raise_task_syntax_error(case, edits):
    text = case[0]
    for insert, where, char in edits:
        where %= len(text) + 1
        text = text[:where] + char + text[where:] if insert else text[:where] + text[where + 1:]
    try:
        task = parse(text)
    except TaskSyntaxError as exc:
        assert 0 <= exc.position <= len(text)
        assert f"at position {exc.position}" in str(exc)
        return
    assert parse(str(task)) == task and str(parse(str(task))) == str(task)


# ---------------------------------------------------------------------------------------------
# Extending the language


@pytest.fixture
def restore_registries():
    relations, named, props = dict(RELATIONS), dict(NAMED_TASKS), set(PROPERTIES)
    yield
    RELATIONS.clear(), RELATIONS.update(relations)
    NAMED_TASKS.clear(), NAMED_TASKS.update(named)
    PROPERTIES.clear(), PROPERTIES.update(props)


def test_define_relation_task_and_property(restore_registries):
    define_relation("touching", "{d2} < 0.0144", "centres within 12 cm")
    define_relation("above_diag", "{ay} - {by} > {ax} - {bx} + {eps_near}")
    PROPERTIES.add("large")
    pos = {"red": (0.0, 0.0), "blue": (0.1, 0.0)}
    assert ev("touching(red, blue)", pos) == 1.0
    assert ev("touching(red, blue)", {"red": (0, 0), "blue": (0.12, 0)}) == 0.0
    assert ev("above_diag(red, blue)", {"red": (0, 0.5), "blue": (0, 0)}) == 1.0
    assert ev("near(large, red)", pos, {"red": ["red"], "blue": ["blue", "large"]}) == 1.0
    pair = define_task("pair_at_pad", "near(red, pad) & near(blue, pad)")
    assert str(pair) == "pair_at_pad" and pair.equivalent("near(red, pad) & near(blue, pad)")
    assert str(parse("pair_at_pad & touching(red, blue)")) == "pair_at_pad & touching(red, blue)"


@pytest.mark.parametrize(
    "name, source, match",
    [
        ("bad name", "{d2} < 1", "identifier"),
        ("gather_to_pad", "{d2} < 1", "already a named task"),
        ("r", "{dist} < 1", "unknown placeholder"),
        ("r", "{d2} <", "bad source"),
        ("r", "{d2", "bad source"),
        ("r", "{d2} + 1", "boolean expression"),
        ("r", "{d2} / 0 > 1", "fails on a sample"),
        ("r", 3, "must be a string"),
    ],
)
def test_define_relation_errors(name, source, match, restore_registries):
    with pytest.raises(ValueError, match=match):
        define_relation(name, source)
    assert "r" not in RELATIONS


def test_define_task_errors(restore_registries):
    with pytest.raises(ValueError, match="already a relation"):
        define_task("near", "near(red, blue)")
    with pytest.raises(TaskSyntaxError):
        define_task("x", "near(red,")
    with pytest.raises(ValueError, match="identifier"):
        define_task("1x", "near(red, blue)")
    with pytest.raises(ValueError, match="at least one term"):
        Task([])


def test_a_long_task_string_is_not_echoed_in_full():
    from iu.tasks import parse

    text = "near(red, blue) & " * 5000 + "near(red"
    with pytest.raises(ValueError) as error:
        parse(text)
    message = str(error.value)
    assert len(message) < 300 and f"{len(text)} characters" in message and "near(red" in message
