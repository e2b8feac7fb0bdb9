# Early fusion: every agent's raw points moved into the ego frame and merged before the encoder.
base: demo_maxfuse.yaml
name: early-demo
data:
  max_pillars: 12000  # the union cloud of up to 4 agents
  merge_clouds: true  # the data layer merges the clouds; the model sees one agent
model:
  mode: early
