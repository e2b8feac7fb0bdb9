# Select2Col at OPV2V scale.
base: opv2v_maxfuse.yaml
name: select2col-opv2v
model:
  fusion: {type: select2col, history_frames: 2}
  comm: {type: select2col, threshold: 0.01, min_weight: 0.0}
