# World4V2X with the measured observability (the model of demo_w_measured) on the urban data
# with the ground truth that remembers: the learned mask M^ says "observed" at a hidden car too
# (0.85-0.94, against 0.82 on empty ground and 0.95-0.97 at a visible car), so CDR's observed
# branch outweighs the memory-conditioned one there; this row zeroes M^ where no agent's ray
# reached. Its control is World4V2X with the same extra epochs. A named variant, not the paper's
# Model 0.
# Trained once (seed 0, 2 epochs from the urban file): not the lever (docs/experiments.md).
base: urban.yaml
name: world4v2x-measured-urban
model:
  som:
    measured: true
