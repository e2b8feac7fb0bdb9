# Where2comm: confidence-map cell selection (threshold 0.01 after Gaussian smoothing) +
# multi-scale per-cell attention fusion (models/baselines/where2comm.py).
base: demo_maxfuse.yaml
name: where2comm-demo
model:
  fusion: {type: where2comm}
  comm: {type: where2comm, threshold: 0.01, smooth_sigma: 1.0}
