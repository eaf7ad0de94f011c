# Our best configuration for a 2-core CPU (measured, see BENCHMARKS.md): the published
# architecture with SiLU instead of Sigmoid, fixed input standardisation, batch 2048, Adam with
# a one-cycle learning-rate schedule peaking at 5e-3, 100 epochs, capped at 30 minutes of wall clock (100 epochs on
# paper-wide.yaml took 17 minutes on the 2-core VM of 2026-12-17; 4-6 minutes on the paper recipe on 2026-12-15's).
name: default
seed: 0
model:
  hidden: [64, 128, 256, 512]
  activation: silu
  normalisation: standard
  bias_init: 0.1
optim:
  lr: 5.0e-3
  weight_decay: 0.0
  batch_size: 2048
  loss: mse
  schedule: onecycle
trainer:
  max_epochs: 100
  max_minutes: 30
  accelerator: auto
  devices: 1
  num_nodes: 1
  strategy: auto
  logger: csv
