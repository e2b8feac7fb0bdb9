# Experiment (issue 9): World4V2X (Model 0, as demo.yaml) on a finer BEV grid: the backbone's first
# block keeps the 0.8 m pillar resolution (stride 1 instead of 2), so the maps and the head are at
# 0.8 m cells instead of 1.6 m (a car is 6 x 2 cells instead of 3 x 1). Every weight keeps its
# shape (it fine-tunes from any demo checkpoint); a training step costs about 2.1x, the maps sent
# 4x the bytes. Chosen on the validation split (docs/experiments.md); its control is
# `demo_framewise_fine`.
base: demo.yaml
name: world4v2x-fine-demo
model:
  encoder:
    layer_strides: [1, 2, 2]
