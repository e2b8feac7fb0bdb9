# CoST at OPV2V scale, REBUILT FROM THE PUBLISHED DESCRIPTION.
base: opv2v_maxfuse.yaml
name: cost-opv2v
model:
  fusion: {type: cost, heads: 8, mlp_dim: 256, history_frames: 2}
  comm: {type: cost, change_threshold: 0.2}
