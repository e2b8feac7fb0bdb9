# CoST, REBUILT FROM THE PUBLISHED DESCRIPTION (no code available): changed cells only are sent,
# one spatio-temporal attention over agents and the ego's past maps (models/baselines/cost.py).
base: demo_maxfuse.yaml
name: cost-demo
model:
  fusion: {type: cost, heads: 4, mlp_dim: 64, history_frames: 2}
  comm: {type: cost, change_threshold: 0.2}
