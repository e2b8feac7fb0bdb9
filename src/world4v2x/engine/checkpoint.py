"""Checkpoints: one dict (model, optimiser, step, RNG, resolved config), written atomically."""

from __future__ import annotations

import os
from pathlib import Path

import torch

from ..config import Config, config_from_dict, config_to_dict, upgrade_stored


class CheckpointError(RuntimeError):
    """A checkpoint cannot be used; the message names the file and the problem."""


def save_checkpoint(path, *, model, cfg: Config, optimizer=None, step: int = 0, epoch: int = 0, best: float | None = None,
                    extra: dict | None = None) -> Path:
    """Writes to ``<path>.tmp`` then renames: a crash never leaves a broken file at ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    net = model.module if hasattr(model, "module") else model
    ckpt = {
        "format": "world4v2x-checkpoint-1",
        "model": net.state_dict(),
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "step": int(step),
        "epoch": int(epoch),
        "best": best,
        "rng_torch": torch.get_rng_state(),
        "config": config_to_dict(cfg),
        "extra": extra or {},
    }
    tmp = path.with_name(path.name + ".tmp")
    try:
        torch.save(ckpt, tmp)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)  # the previous checkpoint at ``path`` is left as it was
        raise CheckpointError(f"{path}: cannot write the checkpoint ({exc})") from exc
    return path


def load_checkpoint(path, map_location="cpu", prefer: str = "best") -> dict:
    """Loads with ``weights_only=True`` (no arbitrary code from pickles).

    A run folder resolves to ``best.pt`` (selected by validation) with ``prefer="best"``, the
    evaluation default, or to ``latest.pt`` (the newest complete state) with ``prefer="latest"``,
    which is what resuming needs; either falls back to the other file when it is absent.
    """
    path = Path(path)
    if path.is_dir():
        order = ("latest.pt", "best.pt") if prefer == "latest" else ("best.pt", "latest.pt")
        for name in order:
            if (path / name).is_file():
                path = path / name
                break
        else:
            raise CheckpointError(f"{path}: run folder holds neither best.pt nor latest.pt")
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises many types for a corrupt file; name the file
        first = (str(exc).strip().splitlines() or [""])[0]
        raise CheckpointError(f"{path}: cannot load checkpoint ({type(exc).__name__}: {first})") from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") != "world4v2x-checkpoint-1":
        raise CheckpointError(f"{path}: not a world4v2x checkpoint")
    ckpt["path"] = str(path)
    return ckpt


def checkpoint_config(ckpt: dict) -> Config:
    return config_from_dict(upgrade_stored(ckpt["config"]), where=f"{ckpt.get('path', 'checkpoint')} (stored config)")


def load_model_state(model, ckpt: dict) -> None:
    """Strict load; a checkpoint of another configuration fails naming the mismatched keys."""
    net = model.module if hasattr(model, "module") else model
    own = net.state_dict()
    theirs = ckpt["model"]
    missing = sorted(set(own) - set(theirs))
    unexpected = sorted(set(theirs) - set(own))
    shape = sorted(k for k in set(own) & set(theirs) if own[k].shape != theirs[k].shape)
    if missing or unexpected or shape:
        parts = []
        if missing:
            parts.append(f"missing {len(missing)} keys (e.g. {', '.join(missing[:4])})")
        if unexpected:
            parts.append(f"unexpected {len(unexpected)} keys (e.g. {', '.join(unexpected[:4])})")
        if shape:
            parts.append("shape mismatch for " + ", ".join(f"{k} {tuple(theirs[k].shape)} vs {tuple(own[k].shape)}" for k in shape[:4]))
        raise CheckpointError(f"{ckpt.get('path', 'checkpoint')}: does not fit this model's configuration: " + "; ".join(parts))
    net.load_state_dict(theirs, strict=True)


def init_from_checkpoint(model, path) -> tuple[list, list]:
    """Warm start: copies every weight of the checkpoint at ``path`` whose name and shape match
    a weight of ``model`` (e.g. a trained Model 3 into World4V2X: encoder, SOM, head); the rest
    keeps its initialisation. Returns (loaded names, model names left as initialised)."""
    ck = load_checkpoint(path, prefer="latest")
    net = model.module if hasattr(model, "module") else model
    own = net.state_dict()
    take = {k: v for k, v in ck["model"].items() if k in own and own[k].shape == v.shape}
    if not take:
        raise CheckpointError(f"{ck['path']}: train.init_from: no weight of this checkpoint fits the model")
    net.load_state_dict(take, strict=False)
    return sorted(take), sorted(set(own) - set(take))
