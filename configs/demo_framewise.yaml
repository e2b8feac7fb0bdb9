# Frame-wise max-fusion baseline (the paper's Model 3): SOM, TCE and CDR off.
base: demo.yaml
name: framewise-demo
model:
  som: {enabled: false}
  tce: {enabled: false}
  cdr: {enabled: false}
