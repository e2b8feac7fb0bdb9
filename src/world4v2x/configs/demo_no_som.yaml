# Table 2, Model 1: World4V2X without SOM (M = 1 everywhere; noise treated uniformly).
base: demo.yaml
name: no-som-demo
model:
  som: {enabled: false}
