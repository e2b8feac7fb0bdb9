# The paper's Model 3, the frame-wise baseline: SOM on, TCE and CDR off (masked features, max
# fusion, the head on X^). Plain max fusion without SOM is `demo_maxfuse`.
base: demo.yaml
name: framewise-demo
model:
  tce: {enabled: false}
  cdr: {enabled: false}
