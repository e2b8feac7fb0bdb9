# Where2comm: confidence-map cell selection (threshold 0.01 after Gaussian smoothing) +
# multi-scale per-cell attention fusion (models/baselines/where2comm.py).
base: demo_maxfuse_coarse.yaml  # 1.6 m cells until retrained on the 0.8 m preset grid
name: where2comm-demo
model:
  fusion: where2comm
  comm: {method: where2comm, threshold: 0.01, smooth_sigma: 1.0}
