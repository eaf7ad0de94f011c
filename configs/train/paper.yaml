# The published hyperparameters (design brief, section 3), unchanged: 10-64-128-256-512-3,
# Sigmoid, Xavier weights, biases 0.1, batch-normalised inputs, 1/2 SSE + L2 (Adam weight
# decay), Adam, batch 128, lr 1e-4, weight decay 1e-5, 300 epochs. Hours on a CPU; not run in CI.
name: paper
seed: 0
model:
  hidden: [64, 128, 256, 512]
  activation: sigmoid
  normalisation: batchnorm
  bias_init: 0.1
optim:
  lr: 1.0e-4
  weight_decay: 1.0e-5
  batch_size: 128
  loss: half_sse
  schedule: constant
trainer:
  max_epochs: 300
  max_minutes: 0
  accelerator: auto
  devices: 1
  num_nodes: 1
  strategy: auto
  logger: csv
