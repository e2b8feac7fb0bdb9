# Max fusion without SOM (as demo_maxfuse.yaml) on the earlier 1.6 m BEV grid: the base of the
# comparison methods' demo configs, which are shipped at that grid until retrained at 0.8 m.
base: demo_maxfuse.yaml
name: maxfuse-coarse-demo
model:
  encoder:
    layer_strides: [2, 2, 2]
train:
  burn_in_frames: 0  # the recipe of the shipped checkpoints on this grid (trained before the burn-in)
