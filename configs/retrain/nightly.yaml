# The nightly retraining job (`training retrain`; deploy/ has the systemd units and a cron line).
# Paths are relative to this file; a bare name is a packaged config (`robot: paper-table3`).
name: nightly
# logs: /some/folder            # field runs, searched recursively for *.mcap; default: the data home's logs/, where `recorder record` writes
recipe: ../dataset/paper-wide.yaml   # synthetic part of every new dataset (the published grid, 30% of it outside the WCW); all logs of the folder are mixed in
train: ../train/default.yaml    # policy: 100 epochs capped at 30 minutes; a fit the cap stops depends on the machine's speed
                                # and load, and the report and the card say so (training.stopped; docs/training.md, "Reproducibility")
robot: ../robot/paper-table3.yaml
start: scratch                  # scratch | fine-tune (from the champion's weights)
benchmark:                      # frozen: the same recipe always builds the same dataset id
  recipe: ../dataset/paper.yaml
  split: test
# field_residual_tol_mm: 1.0    # expert override: on the new logs' lengths, trust a refined pose below this RMS residual;
                                # default: the chi-square test against the robot file's noise model, as replay does
gates:
  r2_tolerance: 0.0005          # challenger's benchmark R^2 may be at most this much below the champion's
  # paired bootstrap (95%) on the benchmark and the held-out field samples, challenger - champion per sample:
  error_margin_mm: 0.1          # the network-alone position error's upper bound may be at most this much worse
  convergence_margin: 0.001     # the cascade convergence's lower bound may be at most this much worse
  # the cascade's cost, paired the same way (a policy: how much more work per sample a better fit may cost):
  iterations_margin: 0.1        # mean iterations' upper bound at most this fraction of the champion's mean worse (0.1: +10%)
  fallback_margin: 0.01         # share needing the wide retry or the global search: upper bound at most this much worse
shadow:                         # the new logs replayed with champion and challenger for the report (informs; gates nothing)
  max_logs: 3                   # the first 3 new logs (0: none); each costs two replays, at most about 50 s per hour of log each
