# World4V2X with AttFuse's per-cell attention aggregation (the model of demo_w_attention) on the
# urban data with the ground truth that remembers: on urban, AttFuse beats the max fusion that
# World4V2X (Model 0) shares with Model 3, so this row asks what the memory adds on that fusion.
# Its control is `urban_attfuse`. A named variant, not the paper's Model 0.
base: urban.yaml
name: world4v2x-attention-urban
model:
  fusion: {type: attention}
