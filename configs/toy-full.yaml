# The toy benchmark at a size whose numbers mean something on the toy set: enough training
# that the losses flatten and enough test meshes (16 per category) for FID / KID / LPIPS to
# separate methods. Sized for <= 90 minutes of `pointuv bench` on 2 CPU cores (set-up
# excluded), so it can run in the background of a working session:
#
#   pointuv bench --config configs/toy-full.yaml --out runs/toy-full --report reports/toy-full
#
# The measured wall time per stage and how the size was chosen: docs/toy-timing.md; the
# committed report (reports/toy-full/) is this config's.
base: toy.yaml
name: toy-full
toyset:
  shapes_per_category: 64   # 48 train + 16 test per category
data:
  test_fraction: 0.25
train:
  steps: 1200               # 50 epochs of the 96 training shapes at batch 4
  cosine_cycle_steps: 1200  # one cosine cycle: the lr has decayed when training stops
  checkpoint_every: 300
  log_every: 25
