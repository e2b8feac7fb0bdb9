# The field's reference settings (OpenCOOD PointPillars on OPV2V, DESIGN.md sec. 7) and the
# World4V2X defaults (sec. 3). Experiment files name this as `base` and hold only what differs.
name: base
data:
  root: data/opv2v
  lidar_range: [-140.8, -40.0, -3.0, 140.8, 40.0, 1.0]
  voxel_size: [0.4, 0.4, 4.0]
  max_points_per_pillar: 32
  max_pillars: 32000
  comm_range: 70.0
  max_agents: 5
  eval_range: [-140.0, -40.0, -3.0, 140.0, 40.0, 1.0]
  clip_length: 4
wild:
  setting: sync
  transmission_delay_ms: 200.0
  backbone_delay_ms: 10.0
  pose_noise_xy: 0.2
  pose_noise_yaw: 0.2
  message_loss: 0.0
model:
  method: world4v2x
  mode: cooperative
  fusion: {type: max}
  encoder:
    pfn_channels: 64
    layer_nums: [3, 5, 8]
    layer_strides: [2, 2, 2]
    num_filters: [64, 128, 256]
    upsample_strides: [1, 2, 4]
    num_upsample_filters: [128, 128, 128]
    shrink_channels: 256
    shrink_stride: 2
  som: {enabled: true, m_min: 0.1}
  tce: {enabled: true, hidden_channels: 64, phi_layers: 2, gru_layers: 2}
  cdr: {enabled: true, steps: 2, alpha_bar_final: 0.5, schedule: linear}
train:
  lr: 0.001
  weight_decay: 0.0001
  batch_size: 4
