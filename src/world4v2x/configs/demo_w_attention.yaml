# World4V2X with AttFuse's per-cell attention aggregation of X^ instead of the
# paper's max pooling; SOM, TCE and CDR as in demo.yaml. Best World4V2X on the validation split; on
# the test split (3 seeds) level with its control `demo_framewise_attention`: the gain over Model 3
# is the aggregation's (docs/experiments.md). A named variant, not the paper's Model 0.
base: demo_coarse.yaml
name: world4v2x-attention-demo
model:
  fusion: {type: attention}
