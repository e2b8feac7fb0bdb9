# Control of the finer-grid experiment (issue 9): the paper's Model 3 (as demo_framewise.yaml) on
# the same 0.8 m BEV grid as `demo_fine` (the backbone's first block at stride 1), so that
# `demo_fine` minus this row measures what TCE + CDR add at that grid.
base: demo_framewise.yaml
name: framewise-fine-demo
model:
  encoder:
    layer_strides: [1, 2, 2]
