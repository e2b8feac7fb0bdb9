# Confidence-V2X, REBUILT FROM A ONE-LINE DESCRIPTION (no code or paper text available): confidence-
# thresholded sparse messages + an information gate at the ego (models/baselines/confidence_v2x.py).
base: demo_maxfuse.yaml
name: confidence-v2x-demo
model:
  fusion: {type: confidence_v2x}
  comm: {type: confidence, threshold: 0.05, smooth_sigma: 1.0}
