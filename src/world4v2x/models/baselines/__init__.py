"""Comparison methods as registered stages plus thin configs (never copied model files).

- ``attention`` (AttFuse-style per-cell attention fusion): ``configs/demo_attfuse.yaml``
- F-Cooper's maxout fusion is the ``max`` fusion with SOM/TCE/CDR off: ``configs/demo_framewise.yaml``
"""

from . import attfuse  # noqa: F401  (registers the fusion)
