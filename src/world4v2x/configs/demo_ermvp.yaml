# ERMVP: score-net sampling (20 % of the cells) + DPC-kNN clustering of what is sent, window
# attention fusion with a global branch (models/baselines/ermvp.py).
base: demo_maxfuse.yaml
name: ermvp-demo
model:
  fusion: {type: ermvp, depth: 1, heads: 4, dim_head: 16, mlp_dim: 64, windows: [4]}
  comm: {type: ermvp, sample_ratio: 0.2, cluster_ratio: 0.2, cluster_k: 10}
