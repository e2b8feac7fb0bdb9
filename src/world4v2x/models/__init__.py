"""Models: a small name -> class registry; methods differ by registered stages and thin configs."""

from __future__ import annotations

from ..config import Config
from . import baselines  # noqa: F401  (registers the baseline stages)
from .compositions import COMPOSITIONS, ego_only
from .outputs import ModelOutput, WorldState
from .world_model import World4V2X

MODELS = {"world4v2x": World4V2X}


def build_model(cfg: Config):
    """Builds the model named by ``cfg.model.method``; unknown names are a clear error."""
    name = cfg.model.method
    if name not in MODELS:
        raise KeyError(f"model.method '{name}' is not registered (known: {', '.join(sorted(MODELS))})")
    return MODELS[name](cfg)


__all__ = ["COMPOSITIONS", "MODELS", "ModelOutput", "World4V2X", "WorldState", "build_model", "ego_only"]
