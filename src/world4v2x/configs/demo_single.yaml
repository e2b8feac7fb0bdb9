# Single-agent detection (no communication), the same detector as the frame-wise rows, no SOM.
base: demo_maxfuse.yaml
name: single-demo
model:
  mode: single
