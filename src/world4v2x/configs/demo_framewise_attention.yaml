# Control for the attention-aggregation variant: Model 3 (SOM on, TCE and CDR off) with AttFuse's
# per-cell attention aggregation of X^ instead of max pooling, at the preset's 0.8 m cells, so that
# `demo_w_attention` minus this row measures what TCE + CDR add on top of the same aggregation.
base: demo_framewise.yaml
name: framewise-attention-demo
model:
  fusion: {type: attention}
