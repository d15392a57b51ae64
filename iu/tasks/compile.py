"""Compiled suites: all K rewards of a scene from one flat xy vector in a few microseconds.

Properties are static, so every argument is resolved to object indices at compile time and the
suite becomes one generated Python function: unpack the floats once, compute each squared
distance and each repeated comparison once, return the K values. Plain Python floats beat NumPy
here: 43 scalar predicates cost less than the overhead of a handful of NumPy calls.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping, Sequence

import numpy as np

from iu.tasks.language import (
    RELATIONS,
    Task,
    _check_parameters,
    _select,
    parse,
    resolve_properties,
)

__all__ = ["CompiledSuite", "compile_suite"]


class CompiledSuite:
    """`compiled(xy) -> float32 array of K rewards`, `xy = [x0, y0, x1, y1, ...]`.

    `xy` is a list, tuple or 1-D NumPy array in `objects` order; the values equal
    `task.evaluate` task by task. The call does not check for NaN (any comparison with NaN is
    false, so NaN positions give 0 rewards). Attributes: `tasks`, `task_names`, `objects`,
    `properties` (object -> canonical properties), `eps_near`, `eps_far`, `source` (the
    generated code). Pickles and copies by recompiling.
    """

    tasks: tuple[Task, ...]
    task_names: tuple[str, ...]
    objects: tuple[str, ...]
    properties: dict[str, frozenset[str]]
    eps_near: float
    eps_far: float
    source: str

    def __call__(self, xy) -> np.ndarray:  # replaced by the generated function
        raise NotImplementedError

    def __reduce__(self):  # the generated class cannot pickle: recompile instead
        return (
            compile_suite,
            (self.tasks, self.objects, self.properties, self.eps_near, self.eps_far),
        )

    def __len__(self) -> int:
        return len(self.tasks)

    def __repr__(self) -> str:
        return (
            f"CompiledSuite({len(self.tasks)} tasks, objects={list(self.objects)}, "
            f"eps_near={self.eps_near}, eps_far={self.eps_far})"
        )

    def xy(self, positions: Mapping) -> list[float]:
        """The flat xy list for a mapping name -> xy (extra names are ignored)."""
        out = []
        for name in self.objects:
            if name not in positions:
                raise ValueError(f"positions has no entry for object {name!r}")
            x, y = positions[name]
            out += (float(x), float(y))
        return out

    def _floats(self, xy) -> list[float]:
        """`xy` as a list of Python floats of the right length, or a clear ValueError."""
        values = xy
        if isinstance(xy, np.ndarray):
            if xy.ndim != 1:
                raise self._bad_input(xy)
            values = xy.tolist()
        elif isinstance(xy, (str, bytes)) or not isinstance(xy, Sequence):
            raise self._bad_input(xy)
        try:
            out = [float(v) for v in values]
        except (TypeError, ValueError):
            raise self._bad_input(xy) from None
        if len(out) != 2 * len(self.objects):
            raise self._bad_input(xy)
        return out

    def _retry(self, xy) -> np.ndarray:
        # The fast path failed: a list holding NumPy scalars or non-numbers, or a wrong length.
        if type(xy) is list and all(type(v) is float for v in xy):
            raise self._bad_input(xy)
        return self(self._floats(xy))

    def _bad_input(self, xy) -> ValueError:
        shape = getattr(xy, "shape", None)
        got = f"an array of shape {shape}" if shape is not None else type(xy).__name__
        if shape is None and hasattr(xy, "__len__"):
            got += f" of length {len(xy)}"
        return ValueError(
            f"compiled suite expects a flat sequence of {2 * len(self.objects)} numbers "
            f"[x0, y0, x1, y1, ...] for objects {', '.join(self.objects)}; got {got}"
        )


def _check_objects(objects) -> tuple[str, ...]:
    if isinstance(objects, str) or not isinstance(objects, Sequence):
        raise ValueError(f"objects must be a sequence of object names, got {objects!r}")
    objects = tuple(objects)
    for name in objects:
        if not isinstance(name, str):
            raise ValueError(f"object names must be strings, got {name!r}")
    duplicates = sorted(n for n, c in Counter(objects).items() if c > 1)
    if duplicates:
        raise ValueError(f"object names must be distinct, repeated: {duplicates}")
    if not objects:
        raise ValueError("objects is empty")
    return objects


def compile_suite(
    tasks,
    objects: Sequence[str],
    properties: Mapping | None = None,
    eps_near: float = 0.15,
    eps_far: float = 0.40,
) -> CompiledSuite:
    """Compile `tasks` (Tasks or strings) for a scene whose objects are `objects`, in order.

    `properties` maps object name -> property names (default: each object's own name).
    Raises ValueError if a task's argument selects no object of the scene.
    """
    if isinstance(tasks, (str, Task)):
        tasks = [tasks]
    try:
        tasks = tuple(parse(t) for t in tasks)
    except TypeError:
        raise ValueError(f"tasks must be a list of tasks, got {tasks!r}") from None
    objects = _check_objects(objects)
    props = resolve_properties(properties, objects)
    params = _check_parameters(eps_near, eps_far)
    literals = {k: repr(v) for k, v in params.items()}
    index = {name: i for i, name in enumerate(objects)}

    # Each task -> list of atoms -> list of pair expressions (strings), before sharing.
    distances: set[tuple[int, int]] = set()
    structure: list[list[list[str]]] = []
    for task in tasks:
        atoms = []
        for atom in task.atoms:
            first = _select(atom.a, objects, props, task, atom)
            second = _select(atom.b, objects, props, task, atom)
            relation = RELATIONS[atom.relation]
            uses_d2 = "d2" in relation.fields()
            pairs = []
            for o1 in first:
                for o2 in second:
                    if o1 == o2:
                        continue
                    i, j = index[o1], index[o2]
                    d2 = f"d{min(i, j)}_{max(i, j)}"
                    if uses_d2:
                        distances.add((min(i, j), max(i, j)))
                    code = relation.source.format(
                        ax=f"x{i}", ay=f"y{i}", bx=f"x{j}", by=f"y{j}", d2=d2, **literals
                    )
                    pairs.append(f"({code})")
            atoms.append(pairs)
        structure.append(atoms)

    # Share a comparison, or a sum of them, that several terms use: compute it once.
    lines: list[str] = []
    shared: dict[str, str] = {}

    def share(code: str, counts: Counter) -> str:
        if counts[code] < 2:
            return code
        if code not in shared:
            shared[code] = f"c{len(shared)}"
            lines.append(f"{shared[code]} = {code}")
        return shared[code]

    pair_counts = Counter(p for atoms in structure for pairs in atoms for p in pairs)
    sums = [[[share(p, pair_counts) for p in pairs] for pairs in atoms] for atoms in structure]
    sum_counts = Counter("+".join(pairs) for atoms in sums for pairs in atoms if len(pairs) > 1)

    values: list[str] = []
    max_value = 0  # the largest value any task can take: a product of pair counts
    for atoms in sums:
        factors, bound = [], 1
        for pairs in atoms:
            bound *= len(pairs)
            if not pairs:
                factors = ["0"]  # no distinct pair: the product is 0 whatever the rest
                break
            factors.append(share("+".join(pairs), sum_counts) if len(pairs) > 1 else pairs[0])
        values.append("*".join(f"({f})" if "+" in f else f for f in factors))
        max_value = max(max_value, bound)

    n = len(objects)
    unpack = ", ".join(f"x{i}, y{i}" for i in range(n))
    body = [f"{unpack}, = xs"]
    # Same arithmetic as Task.evaluate ((xa - xb)^2 + (ya - yb)^2), so the values agree exactly.
    body += [f"dx = x{i} - x{j}; dy = y{i} - y{j}; d{i}_{j} = dx * dx + dy * dy"
             for i, j in sorted(distances)]
    body += lines
    # Counts up to 255 go through bytes, the fastest way from Python ints to a NumPy array.
    if max_value <= 255:
        result = f"_frombuffer(bytes(({', '.join(values)},)), _uint8).astype(_float32)"
    else:
        result = f"_array(({', '.join(values)},), _float32)"
    if not values:
        result = "_array((), _float32)"
    body.append(f"return {result}")
    source = "\n".join(
        ["def __call__(self, xy):",
         "    try:",
         # Plain Python floats: scalar maths on NumPy scalars is several times slower. A
         # non-1-D array gives nested lists, which fail below and end in a clear error.
         "        if type(xy) is _ndarray:",
         "            xs = xy.tolist()",
         "        elif (type(xy) is not list and type(xy) is not tuple)"
         " or type(xy[0]) is not float:",
         "            xs = self._floats(xy)",
         "        else:",
         "            xs = xy"]
        + [f"        {line}" for line in body]
        + ["    except (TypeError, ValueError, IndexError):",
           "        return self._retry(xy)"]
    )
    namespace = {
        "_ndarray": np.ndarray,
        "_frombuffer": np.frombuffer,
        "_array": np.array,
        "_uint8": np.uint8,
        "_float32": np.float32,
    }
    exec(compile(source, "<iu.tasks compiled suite>", "exec"), namespace)  # noqa: S102
    # A subclass per suite, so the call is one Python function call with no wrapper.
    cls = type("CompiledSuite", (CompiledSuite,), {"__call__": namespace["__call__"]})
    compiled = cls.__new__(cls)
    compiled.tasks = tasks
    compiled.task_names = tuple(str(t) for t in tasks)
    compiled.objects = objects
    compiled.eps_near = params["eps_near"]
    compiled.eps_far = params["eps_far"]
    compiled.properties = props
    compiled.source = source
    compiled.max_value = max_value  # the largest reward any of the tasks can give
    return compiled
