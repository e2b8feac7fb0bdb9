# World4V2X whose memory feeds back the aggregated observation X^(t) instead of the refined F(t):
# Phi(H(t-1), X^(t), X^(t-1)). An experiment against the ghosts (docs/experiments.md, "Ghosts"):
# a box CDR made up is not fed back to re-create itself. A named variant, not the paper's Model 0.
# Trained once (seed 0): as many ghosts as World4V2X, so not the lever (docs/experiments.md).
base: demo.yaml
name: world4v2x-fused-feedback-demo
model:
  tce:
    feedback: fused
