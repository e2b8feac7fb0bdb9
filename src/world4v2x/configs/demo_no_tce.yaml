# Table 2, Model 2: World4V2X without TCE (no memory; the denoiser's condition h = 0).
base: demo.yaml
name: no-tce-demo
model:
  tce: {enabled: false}
