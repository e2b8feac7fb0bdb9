# Late fusion: each agent runs the single-agent detector on its own map; the boxes above the
# score threshold are moved into the ego frame and merged with one NMS (trained as single).
base: demo_maxfuse_coarse.yaml  # 1.6 m cells until retrained on the 0.8 m preset grid
name: late-demo
model:
  mode: late
