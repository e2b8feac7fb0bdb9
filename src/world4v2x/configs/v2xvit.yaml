# V2X-ViT at OPV2V scale with the release's sizes: 3 layers, 8 heads x 32, FFN 256, dropout 0.3.
base: opv2v_maxfuse.yaml
name: v2xvit-opv2v
model:
  fusion: {type: v2xvit, depth: 3, heads: 8, dim_head: 32, mlp_dim: 256, dropout: 0.3, windows: [4, 8, 16]}
