"""Exports a training checkpoint for shipping: model weights, step and config, no optimiser state.

``python -m world4v2x.engine.export RUN/latest.pt checkpoints/demo/world4v2x.pt [key=value ...]``

Overrides are limited to what may change on a trained model (the ``eval`` whitelist, e.g.
``model.cdr.inference_noise=false``): they are written into the shipped config.
"""

from __future__ import annotations

import sys

from ..models import build_model
from .checkpoint import load_checkpoint, load_model_state, save_checkpoint


def export(src, dst, overrides: list[str] | None = None) -> None:
    from .inference import trained_config

    ck = load_checkpoint(src, prefer="latest")
    # `name=...` relabels the row; everything else only as far as eval may change it
    names = [o.split("=", 1)[1] for o in overrides or [] if o.startswith("name=")]
    rest = [o for o in overrides or [] if not o.startswith("name=")]
    cfg = trained_config(ck, rest, name=names[-1] if names else None)
    model = build_model(cfg)
    load_model_state(model, ck)
    # the training's own state stays behind with its optimiser (streaming training's lane memory)
    kept = {k: v for k, v in (ck.get("extra") or {}).items() if k != "carried_memory"}
    save_checkpoint(dst, model=model, cfg=cfg, optimizer=None, step=ck["step"], epoch=ck["epoch"], best=ck["best"],
                    extra=kept | {"exported_from": str(ck["path"]), "export_overrides": list(overrides or [])})


if __name__ == "__main__":  # pragma: no cover
    if len(sys.argv) < 3:
        sys.exit("usage: python -m world4v2x.engine.export SRC.pt DST.pt [key=value ...]")
    export(sys.argv[1], sys.argv[2], sys.argv[3:])
