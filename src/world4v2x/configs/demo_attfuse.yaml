# AttFuse-style baseline: per-cell attention fusion, frame-wise (no SOM/TCE/CDR).
base: demo_maxfuse.yaml
name: attfuse-demo
model:
  fusion: {type: attention}
