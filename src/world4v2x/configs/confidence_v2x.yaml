# Confidence-V2X at OPV2V scale, REBUILT FROM A ONE-LINE DESCRIPTION.
base: opv2v_maxfuse.yaml
name: confidence_v2x-opv2v
model:
  fusion: {type: confidence_v2x}
  comm: {type: confidence, threshold: 0.05}
