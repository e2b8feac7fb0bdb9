# World4V2X with the measured observability (the model of demo_w_measured) on the urban data
# with the ground truth that remembers: where the learned mask M^ says "observed" (0.86 at a hidden
# car, 0.82 on empty ground, 0.95 at a visible car), CDR's observed branch outweighs the
# memory-conditioned one; this row zeroes M^ where no agent's ray reached. Its control is World4V2X
# with the same extra epochs. A named variant, not the paper's Model 0.
base: urban.yaml
name: world4v2x-measured-urban
model:
  som:
    measured: true
