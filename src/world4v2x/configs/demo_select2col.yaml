# Select2Col: collaborator weighting/selection by confidence overlap and delay, the ego's two
# past maps as extra inputs, hierarchical attention fusion (models/baselines/select2col.py).
base: demo_maxfuse.yaml
name: select2col-demo
model:
  fusion: {type: select2col, history_frames: 2}
  comm: {type: select2col, threshold: 0.01, min_weight: 0.0}
