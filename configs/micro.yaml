# The smallest end to end: the toy pipeline with everything shrunk so `pointuv bench` runs in
# about a minute on 2 CPU cores (measured: 42 s on an idle machine, 206 s on one shared at a
# load of 8-9, OMP_NUM_THREADS=1; tests/harness/test_bench.py, reports/micro). Its 2 test meshes are
# too few for the gate's sign-flip rows: the CI example is configs/ci.yaml. The numbers mean
# nothing beyond "the pipeline works and is deterministic". Protocol renders are 128 x 128
# with 2 views (a protocol variant: its label and checksum say so).
base: toy.yaml
name: micro
toyset:
  shapes_per_category: 5          # stratified 0.2 split: 1 test + 4 train shapes per category
  texture_resolution: 64
data:
  resolution: 64                  # the toy atlas size: smaller atlases do not fit the charts
  num_points: 64
  style_clusters: 2
  workers: 1
fine:
  render_resolution: 64
  render_crop: 32
  diffusion:
    sample_steps: 4
coarse:
  diffusion:
    sample_steps: 4
train:
  batch_size: 2
  steps: 4
  cosine_cycle_steps: 4
  checkpoint_every: 2
  log_every: 2
eval:
  views: 2
  resolution: 128
  lpips_samples: 2
  lpips_trunk: random
  bootstrap: 20
  t_c_sweep: [0.0, 0.4, 1.0]
bench:
  workers: 2                      # train / sample in 2 single-threaded processes
  sample_batch_size: 1            # each shape sampled alone: a torchrun shard then sees the same batches
                                  # (batched networks round differently, docs/scale.md)
  gallery_shapes: 2
  variety_shapes: 1
  cluster_examples: 2
gate:
  # one test mesh per category gives no bootstrap interval there: a small absolute slack keeps
  # the gate from failing on float noise across machines (a broken checkpoint moves FID by tens)
  margins: {fid: 2.0, kid: 0.005, lpips: 0.005}
methods:
  pvd-tex:
    diffusion: {sample_steps: 4}
