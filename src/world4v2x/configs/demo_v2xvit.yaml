# V2X-ViT: heterogeneous multi-agent attention + multi-scale window attention, delay-aware
# positional encoding and agent prior (models/baselines/v2xvit.py); 1 layer at demo size (the
# release: 3), windows 4/8/16 cells = 6.4/12.8/25.6 m as in the release (1.6 m cells there too).
base: demo_maxfuse_coarse.yaml  # 1.6 m cells until retrained on the 0.8 m preset grid
name: v2xvit-demo
model:
  fusion: {type: v2xvit, depth: 1, heads: 4, dim_head: 16, mlp_dim: 64, windows: [4, 8, 16]}
