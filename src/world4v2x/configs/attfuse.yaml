# AttFuse at OPV2V scale (single-scale per-cell attention, see demo_attfuse.yaml).
base: opv2v_maxfuse.yaml
name: attfuse-opv2v
model:
  fusion: {type: attention}
