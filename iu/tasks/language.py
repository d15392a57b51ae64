"""The grounded task language: vocabulary, AST, parser, canonical printer and evaluation.

A task is a conjunction (`&`, a product) of terms; a term is either a relation between two
property-selected arguments, `near(red, blue)`, or a named compound, `gather_to_pad`. An
argument is one or more properties joined by `+` (`red+cube`): it selects the objects that
have all of them. A relation between selections sums over ordered pairs of distinct objects,
`sum_{o1 != o2} p1(o1) p2(o2) b(o1, o2)` (Cabi et al. 2017, section 4.2).

Equality of tasks is by canonical text: `gather_to_pad` and its formula are different tasks
under `==` (they print differently) but `equivalent` (same multiset of relation terms once
named compounds are expanded).
"""

from __future__ import annotations

import math
import re
import string
from collections.abc import Mapping
from dataclasses import dataclass, field

__all__ = [
    "COLOURS",
    "SHAPES",
    "PROPERTIES",
    "PROPERTY_ALIASES",
    "PARAMETERS",
    "Relation",
    "RELATIONS",
    "define_relation",
    "NAMED_TASKS",
    "define_task",
    "Atom",
    "Named",
    "Task",
    "TaskSyntaxError",
    "parse",
    "find_task",
]

# ---------------------------------------------------------------------------------------------
# Vocabulary. Plain module-level containers so a user can extend the language; the parser reads
# them at parse time.

COLOURS: set[str] = {
    "red", "blue", "green", "yellow", "orange", "purple", "cyan", "magenta", "white", "black",
}
# Canonical `cube` because the playroom's blocks are cubes (SPEC 1) and design.md writes
# `red+cube`; `box` (MuJoCo's geom type) is an alias.
SHAPES: set[str] = {"cube", "sphere", "cylinder"}
PROPERTIES: set[str] = {"fist", "pad"} | COLOURS | SHAPES
PROPERTY_ALIASES: dict[str, str] = {"goal": "pad", "box": "cube"}

# Parameters a relation's source may use, as `{eps_near}` or squared as `{eps_near_sq}`.
PARAMETERS: tuple[str, ...] = ("eps_near", "eps_far")
DEFAULT_PARAMETERS: dict[str, float] = {"eps_near": 0.15, "eps_far": 0.40}

# Any Unicode identifier-like word, so `réd` is reported whole as an unknown name.
_NAME = re.compile(r"[^\W\d]\w*")
# Placeholders a relation's source may use besides the parameters.
_VARIABLES = ("ax", "ay", "bx", "by", "d2")


def canonical_property(name: str) -> str:
    """The canonical spelling of a property name (aliases resolved)."""
    return PROPERTY_ALIASES.get(name, name)


def _property_key(name: str) -> tuple[int, str]:
    # Colour before shape before the rest reads naturally: `red+cube`, not `cube+red`.
    return (0 if name in COLOURS else 1 if name in SHAPES else 2, name)


# ---------------------------------------------------------------------------------------------
# Relations: one source template serves both `evaluate` and the compiled suites, so the two can
# never disagree.


@dataclass(frozen=True)
class Relation:
    """A binary relation on two objects' xy centres.

    `source` is a Python boolean expression template over `{ax} {ay} {bx} {by}` (the two
    centres), `{d2}` (their squared xy distance) and the parameters `{eps_near} {eps_far}`
    (`{eps_near_sq}`, `{eps_far_sq}` squared). Example: near is `{d2} < {eps_near_sq}`.
    `predicate` is the source as a function of those names, for `Task.evaluate`.
    """

    name: str
    source: str
    doc: str = ""
    predicate: object = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        args = ", ".join(_VARIABLES + _PARAM_FIELDS)
        body = self.source.format(**{f: f for f in _VARIABLES + _PARAM_FIELDS})
        predicate = eval(f"lambda {args}: ({body})", {})  # noqa: S307 - a trusted template
        object.__setattr__(self, "predicate", predicate)

    def fields(self) -> frozenset[str]:
        """The placeholder names the source uses."""
        return frozenset(f for _, f, _, _ in string.Formatter().parse(self.source) if f)


_PARAM_FIELDS = tuple(p for name in PARAMETERS for p in (name, name + "_sq"))

# The relation registry: name -> Relation. Add with `define_relation`, remove with `del`.
RELATIONS: dict[str, Relation] = {}


def define_relation(name: str, source: str, doc: str = "") -> Relation:
    """Add (or replace) a relation; see `Relation` for the source template.

    Example: `define_relation("touching", "{d2} < 0.0144")`.
    """
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise ValueError(f"relation name must be an identifier, got {name!r}")
    if name in NAMED_TASKS:
        raise ValueError(f"relation name {name!r} is already a named task")
    if not isinstance(source, str):
        raise ValueError(f"relation source must be a string, got {type(source).__name__}")
    try:
        fields = frozenset(f for _, f, _, _ in string.Formatter().parse(source) if f)
    except ValueError as exc:  # a malformed format string
        raise ValueError(f"bad source for relation {name!r}: {exc}") from None
    unknown = fields - set(_VARIABLES + _PARAM_FIELDS)
    if unknown:
        raise ValueError(
            f"relation {name!r} uses unknown placeholder(s) {sorted(unknown)}; "
            f"known: {', '.join(_VARIABLES + _PARAM_FIELDS)}"
        )
    try:
        relation = Relation(name, source, doc)
    except SyntaxError as exc:
        raise ValueError(f"bad source for relation {name!r}: {exc.msg}") from None
    # Sums of bools are counts; a non-bool source would make evaluate and compiled disagree.
    try:
        sample = relation.predicate(0.1, 0.2, 0.3, 0.5, 0.2, **_check_parameters(0.15, 0.4))
    except Exception as exc:
        raise ValueError(f"relation {name!r} fails on a sample: {exc!r}") from None
    if type(sample) is not bool:
        raise ValueError(
            f"relation {name!r} must be a boolean expression, gave {type(sample).__name__}"
        )
    RELATIONS[name] = relation
    return relation


NAMED_TASKS: dict[str, Task] = {}  # filled below, once Task exists


# ---------------------------------------------------------------------------------------------
# AST


class TaskSyntaxError(ValueError):
    """A task string that does not parse; `.position` is the 0-based character index."""

    def __init__(self, message: str, position: int, text: str = ""):
        super().__init__(message)
        self.position = position
        self.text = text


@dataclass(frozen=True)
class Atom:
    """`relation(a, b)`; `a` and `b` are sorted tuples of canonical property names."""

    relation: str
    a: tuple[str, ...]
    b: tuple[str, ...]

    def __post_init__(self):
        # Canonical arguments whoever builds the atom: aliases resolved, sorted, no repeats.
        for side in ("a", "b"):
            props = getattr(self, side)
            props = props.split("+") if isinstance(props, str) else props
            canonical = {canonical_property(p) for p in props}
            object.__setattr__(self, side, tuple(sorted(canonical, key=_property_key)))

    def __str__(self) -> str:
        return f"{self.relation}({'+'.join(self.a)}, {'+'.join(self.b)})"


@dataclass(frozen=True)
class Named:
    """A named compound such as `gather_to_pad`; prints as its name."""

    name: str

    def __str__(self) -> str:
        return self.name


class Task:
    """A conjunction of terms (`Atom` or `Named`). Immutable; equal and hashed by `str`."""

    __slots__ = ("terms", "_text")

    def __init__(self, terms):
        terms = tuple(terms)
        if not terms:
            raise ValueError("a task needs at least one term")
        for term in terms:
            if not isinstance(term, (Atom, Named)):
                raise ValueError(f"a task's terms are Atom or Named, got {type(term).__name__}")
        object.__setattr__(self, "terms", terms)
        object.__setattr__(self, "_text", " & ".join(map(str, terms)))

    def __setattr__(self, name, value):
        raise AttributeError("Task is immutable")

    def __str__(self) -> str:
        return self._text

    def __repr__(self) -> str:
        return f"Task({self._text!r})"

    def __eq__(self, other) -> bool:
        if not isinstance(other, Task):
            return NotImplemented
        return self._text == other._text

    def __hash__(self) -> int:
        return hash(self._text)

    def __and__(self, other: Task) -> Task:
        if not isinstance(other, Task):
            return NotImplemented
        return Task(self.terms + other.terms)

    def __reduce__(self):  # pickles (e.g. in checkpoints) as text
        return (parse, (self._text,))

    @property
    def atoms(self) -> tuple[Atom, ...]:
        """The relation terms with named compounds expanded, in order."""
        out: list[Atom] = []
        for term in self.terms:
            if isinstance(term, Named):
                out.extend(_named(term.name).atoms)
            else:
                out.append(term)
        return tuple(out)

    def expand(self) -> Task:
        """The same task with named compounds replaced by their formula."""
        return Task(self.atoms)

    def equivalent(self, other: Task | str) -> bool:
        """Same relation terms up to order once named compounds are expanded (`&` commutes)."""
        other = parse(other)
        return sorted(map(str, self.atoms)) == sorted(map(str, other.atoms))

    @property
    def properties(self) -> frozenset[str]:
        """Every property the task mentions."""
        return frozenset(p for atom in self.atoms for p in atom.a + atom.b)

    def objects(self, names, properties: Mapping | None = None) -> list[str]:
        """The objects (in `names` order) that the task's terms select, so those whose positions
        its reward reads; `properties` as in `evaluate`. Raises ValueError if an argument selects
        no object."""
        names = list(names)
        props = _check_properties(properties, names)
        chosen = set()
        for atom in self.atoms:
            chosen.update(_select(atom.a, names, props, self, atom), _select(atom.b, names, props, self, atom))
        return [n for n in names if n in chosen]

    def evaluate(
        self,
        positions: Mapping,
        properties: Mapping | None = None,
        *,
        eps_near: float = DEFAULT_PARAMETERS["eps_near"],
        eps_far: float = DEFAULT_PARAMETERS["eps_far"],
    ) -> float:
        """The task's reward in a state.

        `positions` maps object name -> xy; `properties` maps object name -> iterable of
        property names (default: each object's name is its only property). Raises ValueError
        if an argument selects no object.
        """
        xy = _check_positions(positions)
        props = _check_properties(properties, xy)
        params = _check_parameters(eps_near, eps_far)
        names = list(xy)
        value = 1
        for atom in self.atoms:
            first = _select(atom.a, names, props, self, atom)
            second = _select(atom.b, names, props, self, atom)
            predicate = RELATIONS[atom.relation].predicate
            total = 0
            for o1 in first:
                ax, ay = xy[o1]
                for o2 in second:
                    if o1 != o2:
                        bx, by = xy[o2]
                        # Same arithmetic as the compiled suites, so the two agree exactly.
                        dx = ax - bx
                        dy = ay - by
                        total += predicate(ax, ay, bx, by, dx * dx + dy * dy, **params)
            value *= total
        return float(value)


def _named(name: str) -> Task:
    try:
        return NAMED_TASKS[name]
    except KeyError:
        raise ValueError(f"unknown named task {name!r}; known: {', '.join(NAMED_TASKS)}") from None


def define_task(name: str, formula: Task | str) -> Task:
    """Add a named compound `name` standing for `formula`; returns `Task` of the name."""
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise ValueError(f"task name must be an identifier, got {name!r}")
    if name in RELATIONS:
        raise ValueError(f"task name {name!r} is already a relation")
    NAMED_TASKS[name] = parse(formula).expand()
    return Task((Named(name),))


# ---------------------------------------------------------------------------------------------
# Evaluation helpers


def _check_positions(positions) -> dict[str, tuple[float, float]]:
    if not isinstance(positions, Mapping):
        raise ValueError(
            f"positions must map object name -> xy, got {type(positions).__name__}"
        )
    out = {}
    for name, value in positions.items():
        if not isinstance(name, str):
            raise ValueError(f"object names must be strings, got {name!r}")
        try:
            coords = [float(v) for v in value]
        except (TypeError, ValueError):
            raise ValueError(
                f"position of {name!r} must be two numbers (x, y), got {value!r}"
            ) from None
        if len(coords) != 2:
            raise ValueError(
                f"position of {name!r} must be two numbers (x, y), got {len(coords)}"
            )
        if not all(map(math.isfinite, coords)):
            raise ValueError(f"position of {name!r} is not finite: {coords}")
        out[name] = (coords[0], coords[1])
    return out


def resolve_properties(properties: Mapping | None, objects) -> dict[str, frozenset[str]]:
    """Each object's canonical properties; default: its own name. Extra entries are ignored."""
    if properties is None:
        return {name: frozenset({canonical_property(name)}) for name in objects}
    if not isinstance(properties, Mapping):
        raise ValueError(
            f"properties must map object name -> property names, got {type(properties).__name__}"
        )
    out = {}
    for name in objects:
        if name not in properties:
            raise ValueError(f"properties has no entry for object {name!r}")
        value = properties[name]
        if isinstance(value, str):  # a bare string would be split into letters
            raise ValueError(
                f"properties of {name!r} must be an iterable of names, got the string {value!r}"
            )
        try:
            names = list(value)
        except TypeError:
            raise ValueError(
                f"properties of {name!r} must be an iterable of names, got {value!r}"
            ) from None
        for p in names:
            if not isinstance(p, str):
                raise ValueError(f"properties of {name!r} must be strings, got {p!r}")
        out[name] = frozenset(canonical_property(p) for p in names)
    return out


_check_properties = resolve_properties


def _check_parameters(eps_near, eps_far) -> dict[str, float]:
    params = {}
    for key, value in (("eps_near", eps_near), ("eps_far", eps_far)):
        try:
            value = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"{key} must be a number, got {value!r}") from None
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"{key} must be finite and >= 0, got {value}")
        params[key] = value
        params[key + "_sq"] = value * value
    return params


def select(arg: tuple[str, ...], names, props) -> list:
    """The objects (in `names` order) that have every property of `arg`."""
    need = frozenset(arg)
    return [name for name in names if need <= props[name]]


def _select(arg, names, props, task, atom):
    chosen = select(arg, names, props)
    if not chosen:
        missing = [p for p in arg if not any(p in props[n] for n in names)]
        what = (
            f"property {'+'.join(missing)!r}" if missing
            else f"all of the properties {'+'.join(arg)!r}"
        )
        raise ValueError(
            f"task {str(task)!r}: no object in the scene has {what} "
            f"(term {str(atom)!r}; objects: {', '.join(names)})"
        )
    return chosen


# ---------------------------------------------------------------------------------------------
# Parser: a hand-written recursive descent over the grammar
#   task := conj ('&' conj)*;  conj := NAME | REL '(' arg ',' arg ')';  arg := PROP ('+' PROP)*


def _shown(text: str, position: int, width: int = 60) -> str:
    """`text` quoted for an error message; a long one cut to `width` characters around `position`."""
    if len(text) <= width:
        return repr(text)
    start = max(0, min(position - width // 2, len(text) - width))
    head, tail = ("..." if start else ""), ("..." if start + width < len(text) else "")
    return f"{head}{text[start:start + width]!r}{tail} ({len(text)} characters)"


class _Parser:
    def __init__(self, text: str):
        self.text = text
        self.pos = 0

    def error(self, message: str, position: int | None = None, known: str = "") -> TaskSyntaxError:
        position = self.pos if position is None else position
        where = f"at position {position}"
        if position >= len(self.text):
            where += " (end of input)"
        known = f"; {known}" if known else ""
        return TaskSyntaxError(f"{message} {where} in {_shown(self.text, position)}{known}", position, self.text)

    def skip(self) -> None:
        text, pos = self.text, self.pos
        while pos < len(text) and text[pos].isspace():
            pos += 1
        self.pos = pos

    def peek(self) -> str:
        self.skip()
        return self.text[self.pos : self.pos + 1]

    def expect(self, char: str) -> None:
        if self.peek() != char:
            raise self.error(f"expected {char!r}")
        self.pos += 1

    def name(self, what: str) -> tuple[str, int]:
        self.skip()
        match = _NAME.match(self.text, self.pos)
        if not match:
            raise self.error(f"expected {what}")
        self.pos = match.end()
        return match.group(), match.start()

    def task(self) -> Task:
        terms = [self.conj()]
        while self.peek() == "&":
            self.pos += 1
            terms.append(self.conj())
        if self.peek():
            raise self.error("expected '&' or end of input")
        return Task(terms)

    def conj(self):
        word, start = self.name("a relation or a named task")
        if self.peek() == "(":
            if word not in RELATIONS:
                raise self.error(
                    f"unknown relation {word!r}", start, f"known: {', '.join(RELATIONS)}"
                )
            self.pos += 1
            a = self.arg()
            self.expect(",")
            b = self.arg()
            self.expect(")")
            return Atom(word, a, b)
        if word in NAMED_TASKS:
            return Named(word)
        if word in RELATIONS:
            raise self.error(f"expected '(' after relation {word!r}")
        raise self.error(
            f"unknown task {word!r}",
            start,
            f"relations: {', '.join(RELATIONS)}; named tasks: {', '.join(NAMED_TASKS)}",
        )

    def arg(self) -> tuple[str, ...]:
        props = [self.prop()]
        while self.peek() == "+":
            self.pos += 1
            props.append(self.prop())
        return tuple(props)  # Atom makes it canonical

    def prop(self) -> str:
        word, start = self.name("a property name")
        canonical = canonical_property(word)
        if canonical not in PROPERTIES:
            aliases = ", ".join(f"{k}={v}" for k, v in PROPERTY_ALIASES.items())
            raise self.error(
                f"unknown property {word!r}",
                start,
                f"known: {', '.join(sorted(PROPERTIES))}; aliases: {aliases}",
            )
        return canonical


def parse(text: str | Task) -> Task:
    """Parse a task string (a `Task` is returned as is). Raises `TaskSyntaxError`."""
    if isinstance(text, Task):
        return text
    if not isinstance(text, str):
        raise ValueError(f"a task must be a string or Task, got {type(text).__name__}: {text!r}")
    return _Parser(text).task()


def find_task(tasks, query: Task | str) -> int:
    """Index of `query` in `tasks`: an exact (canonical) match, else an equivalent one."""
    query = parse(query)
    tasks = [parse(t) for t in tasks]
    for i, task in enumerate(tasks):
        if task == query:
            return i
    for i, task in enumerate(tasks):
        if task.equivalent(query):
            return i
    raise ValueError(f"task {str(query)!r} is not among {[str(t) for t in tasks]}")


# The paper's relations in its order (SPEC 2). Distances between centres in xy.
define_relation("north", "{ay} > {by}", "a is north of b: y_a > y_b")
define_relation("south", "{ay} < {by}", "a is south of b: y_a < y_b")
define_relation("east", "{ax} > {bx}", "a is east of b: x_a > x_b")
define_relation("west", "{ax} < {bx}", "a is west of b: x_a < x_b")
define_relation("near", "{d2} < {eps_near_sq}", "distance < eps_near")
define_relation("far", "{d2} > {eps_far_sq}", "distance > eps_far")
define_task("gather_to_pad", "near(red, pad) & near(blue, pad) & near(green, pad)")
