# The strongest comparison row of Table 1 by validation (AttFuse, `demo_attfuse`) on the urban data
# with the ground truth that remembers (the data block of `urban.yaml`).
base: demo_attfuse.yaml
name: attfuse-urban
data:
  root: data/urban
  gt: recent
  recent_frames: 20
