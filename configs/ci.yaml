# The CI regression example (README "Regression gate in CI", docs/ci/): the micro pipeline,
# Point-UV only, with a test set on which the gate's sign-flip rows can fire. With M meshes in a
# row the smallest attainable p is 1 / 2^M, and the gate's two families share
# 1 - gate.level = 0.05 (0.025 each, docs/regression-gate.md), so a row needs 2^M >= 40
# (M >= 6) even before the other rows of its family are counted. A row at its floor has a
# family-wise p of at most (rows in its family) x 1 / 2^M x 2 (min-P is never above Bonferroni):
# with 6 FID / KID rows (chair, table, "all") that is below 0.05 from M = 8 on (0.047; M = 6:
# 0.19), so 8 test meshes per category let every per-category row fail the gate, and "all"
# (16 meshes, 1000 drawn patterns) reaches 1 / 1001. Committed baseline: reports/ci. Cost (about
# 500 CPU-seconds) and what the gate catches: docs/regression-gate.md ("The CI example").
base: micro.yaml
name: ci
toyset:
  shapes_per_category: 16         # test_fraction 0.5: 8 test + 8 train shapes per category
data:
  test_fraction: 0.5
train:
  # the micro config's 4 steps leave Point-UV at flat colours (seam jump, detail 0: the
  # mean-colour row's FID), where a broken sampler or checkpoint changes nothing the gate could
  # see; 100 steps at batch 4 (the toy config's batch) give it its first charts and parts
  batch_size: 4
  steps: 100
  cosine_cycle_steps: 100
  checkpoint_every: 50
  log_every: 25
bench:
  methods: [pointuv]              # the gated method; the other methods' rows are not gated in CI
  lpips_methods: [pointuv]
  sweep_method: ""
gate:
  # margins from the measured spread of same-recipe retrains (docs/regression-gate.md, "Under a
  # trained generator's texture noise"): at 100 training steps a retrain with another train.seed
  # moves FID "all" by +2.7 (sd 1.1), KID by +0.3 x 10^-2 and the seam jump by +0.024 (sd 0.018),
  # and at the default margins 10 of 12 such retrains failed this gate. Each metric that flagged a
  # retrain gets max(default, mean + 2 sd of its worsening over 8 retrains); the rest keep the
  # defaults (config.GateMargins). What it costs in power is in the same section.
  margins: {fid: 14.0, kid: 0.012, lpips: 0.005, seam_jump: 0.06, part_colour: 0.047, detail_energy: 0.30, swd: 0.022}
