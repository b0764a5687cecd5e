# Configuration A (vanilla masked Transformer) at the size of tie_plus_tiny: width 32, 2 heads, 4 blocks.
epochs: 20
batch_size: 4
lr: 8.0e-4
lr_factor: 0.8
lr_patience: 3
model:
  kind: tie
  attention: transformer
  abstract_particles: false
  translation_invariant: true
  history: 3
  target: acceleration
  input_noise: 0.02
  hidden: 32
  heads: 2
  blocks: 4
  ffn: 64
