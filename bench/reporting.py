"""Shared by the benchmark scripts: how a report reaches disk."""

from __future__ import annotations

import json
from pathlib import Path


def write_json_report(path: Path, report: dict) -> None:
    """Write ``report`` as indented JSON, through a temporary file, so that an interrupted run
    never leaves a half-written report in place of the last good one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(report, indent=2) + "\n")
    tmp.replace(path)
