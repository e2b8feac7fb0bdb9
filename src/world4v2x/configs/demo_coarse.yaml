# The demo preset's earlier grid: the backbone's first block at
# stride 2, so the maps and the head are at 1.6 m cells (a car is 3 x 1 cells). World4V2X (Model 0)
# on that grid; its control is `demo_framewise_coarse`: the grid experiment (every other row is at
# the preset's 0.8 m cells).
base: demo.yaml
name: world4v2x-coarse-demo
model:
  encoder:
    layer_strides: [2, 2, 2]
train:
  burn_in_frames: 0  # the recipe of the shipped `world4v2x_coarse.pt` (trained before the burn-in)
