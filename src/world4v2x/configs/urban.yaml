# World4V2X on the simulated `urban` data (world4v2x simulate --preset urban): street canyons,
# kerb-side parking, buses and trucks, so that vehicles go out of every agent's sight. The demo
# model and grid; the ground truth that remembers (data.gt: recent): a vehicle some member agent
# hit within data.recent_frames stays ground truth, one nobody saw is don't-care.
base: demo.yaml
name: world4v2x-urban
data:
  root: data/urban
  gt: recent
  # 2 s: a car hidden behind a passing bus or a parked truck for up to 2 s stays ground truth (at
  # 10 m/s it has moved 20 m, within reach of a belief warped with the ego's motion)
  recent_frames: 20
