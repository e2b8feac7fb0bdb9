# Late fusion at OPV2V scale (see demo_late.yaml).
base: opv2v_maxfuse.yaml
name: late-opv2v
model:
  mode: late
