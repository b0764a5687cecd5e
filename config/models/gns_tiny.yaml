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
  # Each particle keeps its 64 nearest neighbours within R, about 3x the 21-24 of a
  # settled scene (which the cap leaves unchanged): an early model's water clusters in
  # its validation rollouts, and GNS, whose cost goes with the edges, then took about 10x
  # as long per step. PyG-based GNS codes cap their radius graph the same way.
  max_neighbours: 64
