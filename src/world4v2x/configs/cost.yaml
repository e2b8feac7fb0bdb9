# CoST at OPV2V scale, REBUILT FROM THE PUBLISHED DESCRIPTION.
base: opv2v_maxfuse.yaml
name: cost-opv2v
model:
  fusion: cost
  comm: {method: cost, change_threshold: 0.2}
  fusion_args: {heads: 8, mlp_dim: 256, history_frames: 2}
