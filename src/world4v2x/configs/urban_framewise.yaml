# The paper's Model 3 (SOM on, TCE and CDR off) on the urban data with the ground truth that
# remembers: the frame-wise control of `urban` (the model of `demo_framewise`, the data of `urban`).
base: urban.yaml
name: framewise-urban
model:
  tce: {enabled: false}
  cdr: {enabled: false}
