# V2X-ViT: heterogeneous multi-agent attention + multi-scale window attention, delay-aware
# positional encoding and agent prior (models/baselines/v2xvit.py); 2 layers at demo size (with
# one, the non-ego queries of the only layer would never reach the output).
base: demo_maxfuse.yaml
name: v2xvit-demo
model:
  fusion: v2xvit
  fusion_args: {depth: 2, heads: 4, dim_head: 16, mlp_dim: 64, windows: [4, 8, 16]}
