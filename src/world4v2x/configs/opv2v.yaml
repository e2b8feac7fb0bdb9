# World4V2X at OpenCOOD's reference sizes on OPV2V / V2XSet.
base: base.yaml
name: world4v2x-opv2v
