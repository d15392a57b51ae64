"""Turn dataclass configs into command-line flags (CleanRL style: one flag per field, its help
taken from the field's docstring)."""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import textwrap
import types
import typing
from typing import Any


def field_docs(cls: type) -> dict[str, str]:
    """The docstring written under each field of a dataclass, by field name."""
    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    body = ast.parse(source).body[0].body  # type: ignore[attr-defined]
    docs: dict[str, str] = {}
    for node, following in zip(body, body[1:]):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(following, ast.Expr)
            and isinstance(following.value, ast.Constant)
            and isinstance(following.value.value, str)
        ):
            docs[node.target.id] = " ".join(following.value.value.split())
    return docs


def _base_type(annotation: Any) -> tuple[type, bool]:
    """(scalar type, optional?) of a field annotation such as `int | None`."""
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        return (args[0] if len(args) == 1 else str), True
    if origin is typing.Literal:
        return str, False
    return annotation, False


def _parse_bool(text: str) -> bool:
    lowered = text.lower()
    if lowered in ("1", "true", "yes", "on"):
        return True
    if lowered in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


def add_dataclass_flags(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup, cls: type, *, skip: tuple[str, ...] = ()
) -> list[str]:
    """Add one `--field-name` flag per field of `cls`; defaults stay None so that only the flags a
    user gave override the config. Returns the field names added."""
    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    names = []
    for f in dataclasses.fields(cls):
        if f.name in skip or not f.init:
            continue
        kind, optional = _base_type(hints[f.name])
        default = f.default if f.default is not dataclasses.MISSING else None
        if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
            default = f.default_factory()  # type: ignore[misc]
        help_text = docs.get(f.name, "")
        help_text = f"{help_text} (default: {default})" if help_text else f"default: {default}"
        flag = "--" + f.name.replace("_", "-")
        choices = None
        if typing.get_origin(hints[f.name]) is typing.Literal:
            choices = list(typing.get_args(hints[f.name]))
        if kind is bool:
            parser.add_argument(flag, type=_parse_bool, metavar="BOOL", default=None, help=help_text)
        elif kind in (int, float, str):
            parser.add_argument(
                flag, type=kind, default=None, choices=choices, metavar=None if choices else kind.__name__.upper(),
                help=help_text,
            )
        else:
            continue  # nested or structured fields are not flags
        names.append(f.name)
    return names


def overrides(args: argparse.Namespace, names: list[str]) -> dict[str, Any]:
    """The fields among `names` that the user set on the command line."""
    return {n: getattr(args, n) for n in names if getattr(args, n, None) is not None}


def add_agent_flags(parser: argparse.ArgumentParser | argparse._ArgumentGroup, *,
                    skip: tuple[str, ...] = ()) -> list[str]:
    """`--agent NAME` (a preset of iu.agent.config.AGENT_PRESETS) and one flag per AgentConfig
    field; returns the field names added. `agent_from_args` reads them back."""
    from iu.agent.config import AGENT_PRESETS, AgentConfig

    parser.add_argument("--agent", dest="agent_preset", choices=list(AGENT_PRESETS), default=None,
                        help="the named agent that the flags below start from: default (the learning "
                        "study's winner on fig3-left, docs/learning.md) or paper (exactly the SPEC's "
                        "agent, Lillicrap et al. 2016); the defaults shown are the default agent's")
    return add_dataclass_flags(parser, AgentConfig, skip=("preset", *skip))


def agent_from_args(args: argparse.Namespace, names: list[str]):
    """The AgentConfig that `--agent` and the agent flags among `names` ask for, or None if none
    of them was given."""
    from iu.agent.config import agent_config

    given = overrides(args, names)
    preset = getattr(args, "agent_preset", None)
    if preset is None and not given:
        return None
    return agent_config(preset or "default", **given)
