# CoST, REBUILT FROM THE PUBLISHED DESCRIPTION (no code available): changed cells only are sent,
# one spatio-temporal attention over agents and the ego's past maps (models/baselines/cost.py).
base: demo_maxfuse_coarse.yaml  # 1.6 m cells until retrained on the 0.8 m preset grid
name: cost-demo
model:
  fusion: {type: cost, heads: 4, mlp_dim: 64, history_frames: 2}
  comm: {type: cost, change_threshold: 0.2}
