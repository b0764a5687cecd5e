# TIE+ (ours) at the third, smallest size of the speed-vs-accuracy chart: width 32,
# 2 heads of 16, 4 blocks (about 0.04M parameters).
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
  input_noise: 0.02
  hidden: 32
  heads: 2
  blocks: 4
  ffn: 64
  boundary_features: true      # nearest-wall offset as input: lower validation rollout error on all four domains (docs/physics_ablation.md)
