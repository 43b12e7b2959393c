# The toy benchmark at a size whose numbers mean something on the toy set: enough training
# that the losses flatten and enough test meshes (16 per category) for FID / KID / LPIPS to
# separate methods. Sized for <= 90 minutes of `pointuv bench` on 2 CPU cores (set-up
# excluded), so it can run in the background of a working session:
#
#   pointuv bench --config configs/toy-full.yaml --out runs/toy-full --report reports/toy-full
#
# Measured (reports/toy-full/README.md): 136.5 minutes, over the 90-minute target: training
# 78 min, sampling 22, Inception features 19, metrics (mostly LPIPS) 11, renders 4.5. What a
# 90-minute version needs is in docs/toy-timing.md; the committed report is this config's.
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
