# The nightly retraining job (`training retrain`; deploy/ has the systemd units and a cron line).
# Paths are relative to this file; a bare name is a packaged config (`robot: paper-table3`).
name: nightly
# logs: /some/folder            # field runs, searched recursively for *.mcap; default: the data home's logs/, where `recorder record` writes
recipe: ../dataset/paper.yaml   # synthetic part of every new dataset; all logs of the folder are mixed in
train: ../train/default.yaml    # policy: 100 epochs capped at 10 minutes; a fit the cap stops depends on the machine's speed
                                # and load, and the report and the card say so (training.stopped; docs/training.md, "Reproducibility")
robot: ../robot/paper-table3.yaml
start: scratch                  # scratch | fine-tune (from the champion's weights)
benchmark:                      # frozen: the same recipe always builds the same dataset id
  recipe: ../dataset/paper.yaml
  split: test
field_residual_tol_mm: 1.0      # on the new logs' measured lengths, a refined pose is trusted below this RMS residual
gates:
  r2_tolerance: 0.0005          # challenger's benchmark R^2 may be at most this much below the champion's
