"""Comparison methods as registered stages plus thin configs (never copied model files).

| row | config | stages |
|---|---|---|
| late | ``demo_late`` | ``model.mode: late`` (each agent's own detections, NMS in the ego frame) |
| early | ``demo_early`` | ``model.mode: early`` (points merged in the ego frame before the encoder) |
| maxfuse (F-Cooper) | ``demo_maxfuse`` | fusion ``max``, SOM/TCE/CDR off |
| attfuse | ``demo_attfuse`` | fusion ``attention`` |
| v2xvit | ``demo_v2xvit`` | fusion ``v2xvit`` |
| where2comm | ``demo_where2comm`` | comm ``where2comm`` + fusion ``where2comm`` |
| select2col | ``demo_select2col`` | comm ``select2col`` + fusion ``select2col`` |
| ermvp | ``demo_ermvp`` | comm ``ermvp`` + fusion ``ermvp`` |
| cost | ``demo_cost`` | comm ``cost`` + fusion ``cost`` (rebuilt from the description) |
| confidence_v2x | ``demo_confidence_v2x`` | comm ``confidence`` + fusion ``confidence_v2x`` (rebuilt from a one-line description) |
"""

from . import attfuse, confidence_v2x, cost, ermvp, select2col, v2xvit, where2comm  # noqa: F401  (registration)
