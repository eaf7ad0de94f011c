# The demo's short training (`make demo`): default.yaml cut to 30 epochs and 4 minutes.
name: demo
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
  max_epochs: 30
  max_minutes: 4
  accelerator: auto
  devices: 1
  num_nodes: 1
  strategy: auto
  logger: csv
