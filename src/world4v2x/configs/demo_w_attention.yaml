# World4V2X with AttFuse's per-cell attention aggregation of X^ instead of the paper's max pooling;
# SOM, TCE and CDR as in demo.yaml (the preset's 0.8 m cells, the burn-in of its memory). Its
# control is `demo_framewise_attention` (the same aggregation without TCE and CDR): the pair measures
# what the world model adds on top of that aggregation. A named variant, not the paper's Model 0.
base: demo.yaml
name: world4v2x-attention-demo
model:
  fusion: {type: attention}
