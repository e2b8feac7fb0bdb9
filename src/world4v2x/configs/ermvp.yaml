# ERMVP at OPV2V scale with the release's sizes: 3 blocks, 8 heads x 32, window 4, dropout 0.1.
base: opv2v_maxfuse.yaml
name: ermvp-opv2v
model:
  fusion: {type: ermvp, depth: 3, heads: 8, dim_head: 32, mlp_dim: 256, dropout: 0.1, windows: [4]}
  comm: {type: ermvp, sample_ratio: 0.2, cluster_ratio: 0.2, cluster_k: 10}
