# V2X-ViT: heterogeneous multi-agent attention + multi-scale window attention, delay-aware
# positional encoding and agent prior (models/baselines/v2xvit.py); 1 layer at demo size (the
# release: 3), windows of 4/8/16 cells as in the paper and the release: 3.2/6.4/12.8 m on the
# preset's 0.8 m cells (the release's 1.6 m fusion map: 6.4/12.8/25.6 m; 8/16/32 cells here would
# keep the metres at 2.7x the fusion's time per frame, measured on the CPU).
base: demo_maxfuse.yaml
name: v2xvit-demo
model:
  fusion: {type: v2xvit, depth: 1, heads: 4, dim_head: 16, mlp_dim: 64, windows: [4, 8, 16]}
