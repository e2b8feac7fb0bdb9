# World4V2X trained as it is tested, as a stream: each of the batch's clips is a lane that walks
# through its scenario clip after clip and starts from the memory its last clip ended with
# (train.carry_memory), instead of 3 burn-in frames before a random clip. Training then meets
# memories as old as the scenario (up to 40 frames at test) at no extra forward cost. An
# experiment against the ghosts, which grow with the memory's age (docs/experiments.md,
# "Ghosts"); a named variant, not the paper's Model 0. With the demo's 2 lanes it lost 8-9 points
# of validation AP@0.7 against the burn-in recipe (successive steps see nearly the same frames).
base: demo.yaml
name: world4v2x-stream-demo
train:
  burn_in_frames: 0
  carry_memory: true
