# Single-agent detection (no communication), same detector as the frame-wise baseline.
base: demo_framewise.yaml
name: single-demo
model:
  mode: single
