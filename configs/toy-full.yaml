# The toy benchmark at a size whose numbers mean something on the toy set: enough training
# that the losses flatten and enough test meshes (16 per category) for FID / KID / LPIPS to
# separate methods. Sized for <= 90 minutes of `pointuv bench` on 2 CPU cores (set-up
# excluded), so it can run in the background of a working session:
#
#   pointuv bench --config configs/toy-full.yaml --out runs/toy-full --report reports/toy-full
#
# Estimate (not a measured run; see docs/toy-timing.md): ~80 minutes = training 1800 steps x
# 8 stages (~55 min in 2 workers) + sampling / renders / features / metrics for 32 test meshes
# (~23 min, the toy run's per-mesh times x 32 / 6) + render banks of 96 training shapes.
base: toy.yaml
name: toy-full
toyset:
  shapes_per_category: 64   # 48 train + 16 test per category
data:
  test_fraction: 0.25
train:
  steps: 1800               # 75 epochs of the 96 training shapes at batch 4
  cosine_cycle_steps: 1800  # one cosine cycle: the lr has decayed when training stops
  checkpoint_every: 300
  log_every: 25
