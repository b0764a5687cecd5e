# TIE+ (ours) at a CPU-real-time size: width 64, 4 heads, 4 blocks (about 0.16M
# parameters). The shipped checkpoints use it; tie_plus.yaml is the paper-size model.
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
  hidden: 64
  heads: 4
  blocks: 4
  ffn: 128
  boundary_features: true      # nearest-wall offset as input: lower validation rollout error on all four domains (docs/physics_ablation.md)
