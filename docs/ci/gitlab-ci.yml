# Regression gate for GitLab CI: copy to .gitlab-ci.yml (or include it).
# Benchmarks the pushed code on the CI toy set (configs/ci.yaml, 16 test meshes, about 500
# CPU-seconds), gates it against the committed baseline reports/ci (exit 1 = worse fails the job,
# 2 = not comparable), keeps the HTML report and shows the gate per metric in the merge request
# from its JUnit file.
texture-gate:
  image: python:3.11
  script:
    - make venv
    - .venv/bin/pointuv bench --config configs/ci.yaml --out runs/ci --report runs/ci/report --quiet
    - .venv/bin/pointuv regress --baseline reports/ci --method pointuv --checkpoint runs/ci --work runs/ci-regress --junit runs/ci/junit.xml --quiet
  artifacts:
    when: always
    paths:
      - runs/ci/report
    reports:
      junit: runs/ci/junit.xml
