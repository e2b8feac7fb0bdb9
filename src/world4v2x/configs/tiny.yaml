# Tests only: the `tiny` simulated dataset at the smallest sizes.
base: demo.yaml
name: tiny
data:
  root: data/tiny
  lidar_range: [-25.6, -12.8, -3.0, 25.6, 12.8, 1.0]
  voxel_size: [0.8, 0.8, 4.0]
  max_pillars: 1500
  eval_range: [-25.0, -12.5, -3.0, 25.0, 12.5, 1.0]
  max_agents: 3
  clip_length: 2
model:
  encoder:
    pfn_channels: 8
    layer_nums: [1, 1, 1]
    num_filters: [8, 16, 16]
    num_upsample_filters: [8, 8, 8]
    shrink_channels: 16
  tce: {hidden_channels: 8}
  # the paper's literal CDR (the demo's chosen levers are tested with explicit overrides)
  cdr: {denoiser: film, hidden_channels: 8, body_layers: 1, time_embed_dim: 8, denoise_loss_weight: 0.0,
        input_scale: none, inference_noise: true}
  head: {channels: 8}
train:
  batch_size: 2
  epochs: 1
  warmup_steps: 2
  log_every: 1
  val_max_frames: 6
  num_workers: 0
  burn_in_frames: 0  # the tests set it where they test it (tests/test_model.py)
