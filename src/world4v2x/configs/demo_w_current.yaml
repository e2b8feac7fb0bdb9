# World4V2X (the shipped Model 0, frozen) with a current-frame objectness: a heatmap on its own
# aggregation X^ (no memory enters X^ under max pooling), trained alone on the same targets, and
# read at inference by the confirmation rule: a box with a return behind it now must have the
# current heatmap at post.confirm_score within post.confirm_radius of its centre; a box the
# memory alone holds (evidence in the gate's window, none now) is kept. The single-network form
# of scripts/framewise_confirm.py (which asks a second, frame-wise model).
base: demo.yaml
name: world4v2x-current-demo
model:
  head: {current: true}
train:
  init_from: checkpoints/demo/world4v2x.pt
  trainable: [current_head]
  # X^ does not depend on the memory: the burn-in would only run frames the probe never reads
  burn_in_frames: 0
  epochs: 4
  lr: 0.001
# the rule picked on the demo validation split (async): the highest AP@0.7 among the scores that
# keep the ghosts at or below Model 3's (docs/experiments.md); the radius is the two-network rule's
post:
  evidence_frames: 10
  confirm_score: 0.3
  confirm_radius: 2.0
