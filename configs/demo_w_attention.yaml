# Experiment (issue 9): World4V2X with AttFuse's per-cell attention aggregation of X^ instead of the
# paper's max pooling; SOM, TCE and CDR as in demo.yaml. Best on the validation split so far
# (docs/experiments.md); not yet the shipped Model 0 (its Table 2 rows and seeds are not trained).
base: demo.yaml
name: world4v2x-attention-demo
model:
  fusion: attention
