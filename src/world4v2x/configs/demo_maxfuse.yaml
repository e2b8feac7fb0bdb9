# F-Cooper-style max fusion: SOM, TCE and CDR off (no observability mask, no memory, no refinement).
base: demo.yaml
name: maxfuse-demo
model:
  som: {enabled: false}
  tce: {enabled: false}
  cdr: {enabled: false}
