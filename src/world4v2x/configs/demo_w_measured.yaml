# World4V2X with the measured observability (model.som.measured): the mask that mixes CDR's two
# noise predictions (eq. 7) is also 0 where no agent's LiDAR returned a point, so the occluded
# branch, conditioned on the memory h, refines the shadows of buildings and buses instead of the
# observed branch pulling them towards the empty current map. An experiment on why the memory of
# a hidden car fades (docs/experiments.md). A named variant, not the paper's Model 0.
# Trained on urban only (urban_w_measured): not the lever there (docs/experiments.md).
base: demo.yaml
name: world4v2x-measured-demo
model:
  som:
    measured: true
