# TIE+ as shipped (our defaults): abstract particles, translation-invariant implicit
# edges, 3 velocities of history, acceleration target, random-walk input noise.
# Train: train --config config/models/tie_plus.yaml --data data/<domain> out=runs/<domain>_tie_plus
epochs: 20
batch_size: 4
lr: 8.0e-4
lr_factor: 0.8
lr_patience: 3
model:
  kind: tie
  attention: tie
  abstract_particles: true
  translation_invariant: true
  history: 3
  target: acceleration
  input_noise: 0.02      # m/s at the last history step (about 3e-4 m per frame at 60 Hz)
  boundary_features: true      # nearest-wall offset as input: lower validation rollout error on all four domains (docs/physics_ablation.md)
