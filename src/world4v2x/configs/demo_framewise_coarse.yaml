# Model 3 (as demo_framewise.yaml) on the earlier 1.6 m BEV grid: the control of `demo_coarse`.
base: demo_framewise.yaml
name: framewise-coarse-demo
model:
  encoder:
    layer_strides: [2, 2, 2]
train:
  burn_in_frames: 0  # the recipe of the shipped checkpoints on this grid (trained before the burn-in)
