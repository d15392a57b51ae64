"""A run's metrics table: metrics.jsonl, one JSON row per evaluation (kept free of torch so
that plotting stays light)."""

from __future__ import annotations

import json
from pathlib import Path

from iu.experiments.files import read_text

METRICS_NAME = "metrics.jsonl"


def read_metrics_file(path: Path) -> list[dict]:
    """The rows of a metrics.jsonl; a half-written last line (a run killed mid-write) is dropped,
    and a step that appears twice keeps its last row."""
    if not path.exists():
        return []
    lines = [line for line in read_text(path).splitlines() if line.strip()]
    rows = []
    for i, line in enumerate(lines):
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            if i == len(lines) - 1:
                break
            raise ValueError(f"{path} line {i + 1} is not valid JSON") from None
        if not isinstance(row, dict) or isinstance(row.get("step"), bool) or not isinstance(row.get("step"), int):
            raise ValueError(f"{path} line {i + 1} is not a metrics row (an object with an integer step)")
        rows.append(row)
    # A step evaluated twice (a run resumed from its step-0 checkpoint before that was fixed)
    # keeps its last row, so every step appears once.
    return list({row.get("step"): row for row in rows}.values())
