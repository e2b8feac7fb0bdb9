# Where2comm at OPV2V scale (threshold 0.01, Gaussian k5 sigma 1).
base: opv2v_maxfuse.yaml
name: where2comm-opv2v
model:
  fusion: {type: where2comm}
  comm: {type: where2comm, threshold: 0.01, smooth_sigma: 1.0}
