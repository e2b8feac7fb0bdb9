"""Models: a small name -> class registry; methods differ by registered stages and thin configs."""

from __future__ import annotations

from ..config import Config
from . import baselines  # noqa: F401  (registers the baseline stages)
from .world_model import ModelOutput, World4V2X, WorldState, ego_only

MODELS = {"world4v2x": World4V2X}


def build_model(cfg: Config):
    """Builds the model named by ``cfg.model.method``; unknown names are a clear error."""
    name = cfg.model.method
    if name not in MODELS:
        raise KeyError(f"model.method '{name}' is not registered (known: {', '.join(sorted(MODELS))})")
    return MODELS[name](cfg)


__all__ = ["MODELS", "ModelOutput", "World4V2X", "WorldState", "build_model", "ego_only"]
