# Regression gate for GitHub Actions: copy to .github/workflows/texture-gate.yml.
# Benchmarks the pushed code on the CI toy set (configs/ci.yaml: generated, prepared, trained and
# sampled by `pointuv bench`, 16 test meshes, about 500 CPU-seconds), gates it against the
# committed baseline reports/ci (exit 1 = worse fails the job, 2 = not comparable, e.g. a baseline
# of an older schema), keeps the HTML report as an artifact and shows the gate per metric from its
# JUnit file.
name: texture-gate
on: [push, pull_request]
jobs:
  gate:
    runs-on: ubuntu-latest
    steps:
      - uses: actions/checkout@v4
      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
      - name: Install (pinned versions, no download at run time)
        run: make venv
      - name: Benchmark on the CI toy set
        run: .venv/bin/pointuv bench --config configs/ci.yaml --out runs/ci --report runs/ci/report --quiet
      - name: Gate against the committed baseline
        run: .venv/bin/pointuv regress --baseline reports/ci --method pointuv --checkpoint runs/ci --work runs/ci-regress --junit runs/ci/junit.xml --quiet
      - name: Keep the report
        if: always()
        uses: actions/upload-artifact@v4
        with:
          name: texture-report
          path: runs/ci/report
      - name: Show the gate per metric
        if: always()
        uses: mikepenz/action-junit-report@v4
        with:
          report_paths: runs/ci/junit.xml
