# World4V2X trained with a 12-frame burn-in instead of 3: each training clip starts from the memory
# the model itself built over up to 12 frames before it. An experiment against the ghosts
# (docs/experiments.md, "Ghosts"): at test the memory runs 40 frames, and World4V2X's ghosts per
# frame grow with the frame's index in the scenario (4.4 in frames 0-9, 9.4 in 30-39), while
# training with 3 burn-in frames never shows the model a memory older than 6. A named variant,
# not the paper's Model 0.
base: demo.yaml
name: world4v2x-burn12-demo
train:
  burn_in_frames: 12
