# The embedded default: the procedural toy set, sized so `pointuv bench` runs on 2 CPU cores
# in minutes. Same code and network wiring as the paper configs (the authors' networks); only
# sizes differ. Evaluation uses the paper's protocol unchanged (4 views, 512 x 512, TF-Inception).
name: toy
seed: 0
category: all
data:
  resolution: 64
  num_points: 256
  gutter: 2
  dilate: 4
  style_clusters: 4
  backproject_views: 16
  backproject_resolution: 128
  workers: 2
toyset:
  categories: [chair, table]
  shapes_per_category: 16
  seed: 0
  texture_resolution: 256
coarse:
  width_multiplier: 0.25
  voxel_resolution_multiplier: 0.5
  center_multiplier: 0.125       # K = 256 points: SA centres 128/32/8/2 instead of 1024/256/64/16
  diffusion:
    sample_steps: 50
fine:
  channels: [16, 32, 48, 64, 96]
  encoder_blocks: [1, 1, 1, 1, 2]
  decoder_blocks: [2, 2, 2, 2, 3]
  norm_groups: 8                # 2 channels per group at level 0, as the paper's 32 channels / 16 groups
  shape_encoding_dim: 16
  render_resolution: 128
  render_crop: 64
  diffusion:
    sample_steps: 50
train:
  batch_size: 4
  steps: 220                # sized so the whole `make demo` (8 methods, 6-point t_c sweep) fits
  cosine_cycle_steps: 220  # in 15 minutes on 2 CPU cores (measured: docs/toy-timing.md)
  ema_decay: 0.99
  checkpoint_every: 110
  log_every: 25
eval:
  bootstrap: 100
  lpips_trunk: auto        # the paper's AlexNet-LPIPS when its ImageNet file is found, else ST-LPIPS
                           # (calibrated, not the paper's; every table says so): docs/protocol.md, "LPIPS"
  lpips_samples: 3
  batch_size: 16
  t_c_sweep: [0.0, 0.2, 0.4, 0.6, 0.8, 1.0]   # every 0.2 (the paper's configs: every 0.1)
bench:
  samples_per_shape: 1
  workers: 2               # train stages / sample sets in 2 single-threaded processes
methods:
  texture-fields:            # paper: 512-d shape code and latent, width 128, 16384 texels per step
    c_dim: 128
    z_dim: 128
    hidden_size: 64
    encoder_hidden: 64
    query_points: 1024
  pvd-tex:                   # PVD's diffusion (linear betas, T = 1000, eps), quarter-width PVCNN2
    width_multiplier: 0.25
    voxel_resolution_multiplier: 0.5
    train_points: 0          # every valid texel, as the paper
    diffusion:
      sample_steps: 50       # respaced from T = 1000 (the rest is PVD's, see baselines/pvd_tex.py)
