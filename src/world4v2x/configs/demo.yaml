# The main job on the simulated `demo` dataset, sized for a CPU (DESIGN.md budget:
# ~0.3 s per training frame on a 128 x 64 pillar grid with 3 agents; the 0.8 m BEV grid costs
# about 2.1x that per step).
base: base.yaml
name: world4v2x-demo
data:
  root: data/demo
  lidar_range: [-51.2, -25.6, -3.0, 51.2, 25.6, 1.0]
  voxel_size: [0.8, 0.8, 4.0]
  max_pillars: 6000
  eval_range: [-50.0, -25.0, -3.0, 50.0, 25.0, 1.0]
  max_agents: 4
  clip_length: 3  # DESIGN default is 4; 3 keeps the CPU budget (the shipped checkpoints use 3)
  clip_stride: 2
model:
  encoder:
    pfn_channels: 32
    # the first block keeps the 0.8 m pillar resolution: 0.8 m BEV cells (a car is 6 x 2 cells),
    # chosen on the validation split over 1.6 m cells ([2, 2, 2], `demo_coarse`)
    layer_strides: [1, 2, 2]
    layer_nums: [1, 2, 2]
    num_filters: [32, 64, 128]
    num_upsample_filters: [64, 64, 64]
    shrink_channels: 64
    shrink_stride: 1
  tce: {hidden_channels: 32}
  # CDR as the paper writes it (FiLM denoiser, detection loss only) except the start of the reverse
  # chain at inference, chosen on the validation split (docs/experiments.md): noise-free,
  # F_S = sqrt(abar_S) X^. The U-Net denoiser / denoising loss / RMS scale levers were worse there.
  cdr: {hidden_channels: 48, body_layers: 2, inference_noise: false}
  head: {channels: 32}
train:
  batch_size: 2
  epochs: 3
  # sync-then-async recipe: the last quarter of the steps sees delay and pose noise
  async_finetune_fraction: 0.25
  # truncated BPTT with a burn-in: each clip starts from the memory the model itself carries over
  # the 3 frames before it (eval mode, no gradient), so the loss sees the older memories of the
  # test stream; models without a memory skip it. Chosen on the validation split
  # (docs/experiments.md): sync / async AP@0.7 59.71 / 55.75 against 55.73 / 50.37
  # without it. Costs about 1.4x per World4V2X step.
  burn_in_frames: 3
  warmup_steps: 30
  ckpt_every: 100
  val_max_frames: 0  # the whole validation split (3 scenarios)
  num_workers: 1  # the loader in a worker process overlaps the step (measured 1.2x, benchmarks/train_speed.py)
