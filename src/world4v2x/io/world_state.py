"""The simulator's world-state file: ``<scenario>/world_state.json``, every vehicle of the scene
per frame (its frame-yaml entry, ``cav``, and ``hits``: LiDAR returns per agent id). A file, not a
folder, so the OPV2V layout stays exactly what other loaders read (they take every folder for an
agent). Written by the simulator; read and checked by ``data.dataset.load_world_state``."""

from __future__ import annotations

import json
import os
from pathlib import Path

WORLD_STATE_FILE = "world_state.json"
WORLD_STATE_FORMAT = "world4v2x-world-state-1"


def write_world_state(scn_dir: Path, agent_ids: list, frames: dict) -> Path:
    """Writes ``scn_dir/world_state.json`` from ``frames`` {stem: {vehicle id: entry}} atomically
    (a temporary file renamed over it)."""
    doc = {"format": WORLD_STATE_FORMAT, "agents": [int(a) for a in agent_ids],
           "frames": {stem: {str(v): e for v, e in veh.items()} for stem, veh in frames.items()}}
    tmp = Path(scn_dir) / (WORLD_STATE_FILE + ".tmp")
    tmp.write_text(json.dumps(doc, separators=(",", ":")))
    os.replace(tmp, Path(scn_dir) / WORLD_STATE_FILE)
    return Path(scn_dir) / WORLD_STATE_FILE
