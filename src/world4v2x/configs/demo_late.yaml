# Late fusion: each agent runs the single-agent detector on its own map; the boxes above the
# score threshold are moved into the ego frame and merged with one NMS (trained as single).
base: demo_maxfuse.yaml
name: late-demo
model:
  mode: late
