# Frame-wise rows at OpenCOOD's reference sizes: World4V2X's encoder and head, SOM/TCE/CDR off
# (F-Cooper's maxout fusion). The other OPV2V-scale method configs build on this file.
base: opv2v.yaml
name: maxfuse-opv2v
model:
  som: {enabled: false}
  tce: {enabled: false}
  cdr: {enabled: false}
