"""A run's metrics table: metrics.jsonl, one JSON row per evaluation (kept free of torch so
that plotting stays light)."""

from __future__ import annotations

import json
from pathlib import Path

METRICS_NAME = "metrics.jsonl"


def read_metrics_file(path: Path) -> list[dict]:
    """The rows of a metrics.jsonl; a half-written last line (a run killed mid-write) is dropped,
    and a step that appears twice keeps its last row."""
    if not path.exists():
        return []
    lines = [line for line in path.read_text().splitlines() if line.strip()]
    rows = []
    for i, line in enumerate(lines):
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            if i == len(lines) - 1:
                break
            raise ValueError(f"{path} line {i + 1} is not valid JSON") from None
    # A step evaluated twice (a run resumed from its step-0 checkpoint before that was fixed)
    # keeps its last row, so every step appears once.
    return list({row.get("step"): row for row in rows}.values())
