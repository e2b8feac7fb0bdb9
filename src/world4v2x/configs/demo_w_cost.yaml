# World4V2X on CoST's aggregation: CoST's communication (only the cells that changed since the
# last message the ego holds) and its spatio-temporal attention over the agents and the ego's
# past maps in place of max pooling, with SOM, TCE, CDR and the burn-in of demo.yaml on top. Its
# control is the `cost` row (demo_cost.yaml): the difference is what the world model adds to the
# strongest aggregation of Table 1. A named variant, not the paper's Model 0 (shipped as
# checkpoints/demo/w_cost.pt).
base: demo.yaml
name: world4v2x-cost-demo
model:
  fusion: {type: cost, heads: 4, mlp_dim: 64, history_frames: 2}
  comm: {type: cost, change_threshold: 0.2}
