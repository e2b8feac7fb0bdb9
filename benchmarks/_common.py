"""Shared by the benchmark scripts."""

from __future__ import annotations

import json
from pathlib import Path


def write_json(path, obj) -> None:
    """Writes a benchmark's results (creating the folder); no-op when ``path`` is None."""
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(obj, indent=2))
        print(f"wrote {path}")
