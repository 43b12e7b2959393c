# Paper scale (ICCV 2023, section 4 and supplement): 512 x 512 atlas, K = 4096 points,
# PVD's PVCNN2 table for the coarse stage, the supplement's U-Net for the fine stage,
# 1024-step cosine schedule, batch 8, AdamW 2e-4, EMA 0.9995, 4 views at 512 for evaluation.
name: paper
seed: 0
data:
  resolution: 512
  num_points: 4096
  style_clusters: 40
  style_pca: 5
coarse:                      # the authors' released network (27,799,302 parameters; docs/authors.md)
  width_multiplier: 1.0
  dropout: 0.2
  level0_skip: xyz           # level-0 FP skip [xyz, normal, f_g]
  shape_encoder_activation: relu   # ReLU, ReLU, no activation
  style_projection: false    # style guidance is the embedding alone
  shape_map: release         # coord / normal off the charts as their release has them (docs/authors.md)
  vb_terms: authors          # their coarse loss: VB term unscaled, no t = 0 term
  diffusion:
    sample_steps: 1024
  sampler: {preset: authors}   # their released sampler (docs/samplers.md); "pointuv" = ours
fine:                        # the authors' released U-Net (53,254,435 parameters)
  channels: [32, 64, 128, 192, 384]
  norm_groups: 16
  encoder_blocks: [1, 2, 2, 2, 4]
  decoder_blocks: [2, 3, 3, 3, 5]
  p_hybrid: 0.3
  hybrid_drop: batch         # their coarse map is kept or dropped once per batch
  coarse_source: release     # trained on their released coarse maps where a shape has one
  shape_map: release
  t_c: 0.4
  render_resolution: 1024
  render_crop: 224
  diffusion:
    sample_steps: 1024
  sampler: {preset: authors}   # beta_tilde, state renormalised, no clamp, coarse -1 off-chart, mask + dilate
train:
  batch_size: 8
  ema_decay: 0.9995
  lr: 2.0e-4
eval:
  views: 4
  resolution: 512
  lpips_samples: 5
  bootstrap: 1000
methods:
  texture-fields:            # Texture Fields' VAE (Oechsle et al. 2019)
    c_dim: 512
    z_dim: 512
    hidden_size: 128
    num_blocks: 5
    query_points: 16384      # the pixels of one 128 x 128 view
  pvd-tex:                   # PVD's generation setup on one point per valid texel of the 512 x 512 atlas
    width_multiplier: 1.0
    voxel_resolution_multiplier: 1.0
    embed_dim: 64
    dropout: 0.1
    attention: true
    use_normals: false
    train_points: 0
    diffusion: {steps: 1000, schedule: linear, beta_start: 1.0e-4, beta_end: 0.02,
                parameterization: eps, variance: beta_tilde, sample_steps: 1000, sampler: ancestral}
