# World4V2X on urban (checkpoints/urban/world4v2x.pt, frozen) with its current-frame objectness:
# the recipe of demo_w_current (a heatmap on X^ trained alone on the same targets, read by the
# confirmation rule after the evidence gate) on the urban data, with the urban gate window (the
# window of the ground truth that remembers, data.recent_frames). Measured and not kept: on the urban
# validation split the rule picks score 0, the gate alone (every score costs more AP than its ghosts
# are worth; docs/experiments.md), so no urban file of it is shipped; this config reproduces the trial.
base: urban.yaml
name: world4v2x-current-urban
model:
  head: {current: true}
train:
  init_from: checkpoints/urban/world4v2x.pt
  trainable: [current_head]
  burn_in_frames: 0
  epochs: 4
  lr: 0.001
post:
  evidence_frames: 20
  confirm_score: 0.3
  confirm_radius: 2.0
