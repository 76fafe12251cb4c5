"""What every benchmark does with its results: a table and JSON on stdout, JSON on disk."""

from __future__ import annotations

import json
from pathlib import Path

from sim.files import atomic_write_text


def emit(results: dict, table: str, json_path: str | None) -> dict:
    """Print ``table`` and the JSON of ``results``; write the JSON atomically to ``json_path``."""
    text = json.dumps(results, indent=2)
    print(table)
    print(text)
    if json_path:
        atomic_write_text(Path(json_path), text)
    return results
