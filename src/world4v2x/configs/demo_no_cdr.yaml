# SOM + TCE without CDR (not a row of the paper's Table 2): the belief h reaches the head through a
# zero-initialised 1x1 projection added to X^, so the row measures what the memory adds.
base: demo.yaml
name: no-cdr-demo
model:
  cdr: {enabled: false}
