# Configuration B: implicit edges without the normalisation of eq. 15-17.
# Train: train --config config/models/implicit.yaml --data data/<domain> out=runs/<domain>_implicit
epochs: 20
batch_size: 4
lr: 8.0e-4
lr_factor: 0.8
lr_patience: 3
model:
  kind: tie
  attention: implicit
  abstract_particles: false
  translation_invariant: true
  history: 3
  target: acceleration
  input_noise: 0.02      # m/s at the last history step (about 3e-4 m per frame at 60 Hz)
