# Early fusion at OPV2V scale (see demo_early.yaml).
base: opv2v_maxfuse.yaml
name: early-opv2v
data:
  max_pillars: 70000  # OpenCOOD's test-time cap for early fusion
  merge_clouds: true
model:
  mode: early
