"""Atomic files: a checkpoint or a config is either the old one or the new one, never half of each."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from iu.experiments.files import atomic_write, atomic_write_bytes, read_text

CHECKPOINT_NAME = "checkpoint.pt"


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> None:
    """Write `payload` with torch.save to `path` atomically (temp file, fsync, rename)."""
    atomic_write(Path(path), lambda handle: torch.save(payload, handle))


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint written by `save_checkpoint`; a clear error if it is missing or damaged."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"no checkpoint at {path}")
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # a damaged file: say which, not where in pickle it broke
        raise ValueError(f"cannot read checkpoint {path}: {exc}") from None


def load_replay(run_dir: str | Path) -> dict[str, Any]:
    """The replay state (`ReplayBuffer.state_dict`) in a run folder's checkpoint; a ValueError
    naming the run if the checkpoint holds no transitions."""
    replay = load_checkpoint(Path(run_dir) / CHECKPOINT_NAME).get("replay")
    if not replay or not int(replay["size"]):
        raise ValueError(f"{run_dir}: its checkpoint holds no replay (trained with save_replay off?)")
    return replay


def write_json(path: str | Path, data: Any) -> None:
    """Write `data` as indented JSON, atomically."""
    text = json.dumps(data, indent=2, sort_keys=False) + "\n"
    atomic_write_bytes(Path(path), text.encode())


def read_json(path: str | Path) -> Any:
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"no file {path}")
    try:
        return json.loads(read_text(path))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path} is not valid JSON: {exc}") from None
