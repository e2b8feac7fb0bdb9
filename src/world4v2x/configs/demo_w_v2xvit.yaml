# World4V2X on V2X-ViT's aggregation: V2X-ViT's fusion (heterogeneous multi-agent attention +
# multi-scale window attention, delay-aware positional encoding, agent prior; exactly the section of
# demo_v2xvit.yaml) in place of max pooling, with SOM, TCE, CDR and the burn-in of demo.yaml on top.
# Its control is the `v2xvit` row: the difference is what the world model adds to the comparison
# row that leads World4V2X's max pooling at async AP@0.7. A named variant, not the paper's Model 0.
base: demo.yaml
name: world4v2x-v2xvit-demo
model:
  fusion: {type: v2xvit, depth: 1, heads: 4, dim_head: 16, mlp_dim: 64, windows: [4, 8, 16]}
