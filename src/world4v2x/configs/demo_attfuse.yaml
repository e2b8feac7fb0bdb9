# AttFuse-style baseline: per-cell attention fusion, frame-wise (no SOM/TCE/CDR).
base: demo_maxfuse_coarse.yaml  # 1.6 m cells until retrained on the 0.8 m preset grid
name: attfuse-demo
model:
  fusion: attention
