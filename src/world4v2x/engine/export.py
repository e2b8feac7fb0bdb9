"""Exports a training checkpoint for shipping: model weights, step and config, no optimiser state.

``python -m world4v2x.engine.export RUN/latest.pt checkpoints/demo/world4v2x.pt``
"""

from __future__ import annotations

import sys

from ..models import build_model
from .checkpoint import checkpoint_config, load_checkpoint, load_model_state, save_checkpoint


def export(src, dst) -> None:
    ck = load_checkpoint(src)
    cfg = checkpoint_config(ck)
    model = build_model(cfg)
    load_model_state(model, ck)
    save_checkpoint(dst, model=model, cfg=cfg, optimizer=None, step=ck["step"], epoch=ck["epoch"], best=ck["best"],
                    extra=ck.get("extra", {}) | {"exported_from": str(ck["path"])})


if __name__ == "__main__":  # pragma: no cover
    if len(sys.argv) != 3:
        sys.exit("usage: python -m world4v2x.engine.export SRC.pt DST.pt")
    export(sys.argv[1], sys.argv[2])
