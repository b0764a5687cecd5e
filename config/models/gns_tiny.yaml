# GNS baseline at the size of tie_plus_tiny (latent 32):
# same data, inputs, noise, schedule and time budget.
epochs: 20
batch_size: 4
lr: 8.0e-4
lr_factor: 0.8
lr_patience: 3
model:
  kind: gns
  history: 3
  target: acceleration
  input_noise: 0.02
  gns_steps: 4
  gns_latent: 32
