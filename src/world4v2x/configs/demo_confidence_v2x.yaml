# Confidence-V2X, REBUILT FROM A ONE-LINE DESCRIPTION (no code or paper text available): confidence-
# thresholded sparse messages + an information gate at the ego (models/baselines/confidence_v2x.py).
base: demo_maxfuse_coarse.yaml  # 1.6 m cells until retrained on the 0.8 m preset grid
name: confidence-v2x-demo
model:
  fusion: {type: confidence_v2x}
  comm: {type: confidence, threshold: 0.05, smooth_sigma: 1.0}
