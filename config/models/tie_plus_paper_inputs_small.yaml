# TIE+ with the paper's inputs and target (absolute z-scored position and velocity in the token,
# one velocity, velocity target, r/s LayerNorms, no input noise) at the size of
# tie_plus_small: the ablation of our input/target/noise choices at equal size.
epochs: 20
batch_size: 4
lr: 8.0e-4
lr_factor: 0.8
lr_patience: 3
model:
  kind: tie
  attention: tie
  abstract_particles: true
  translation_invariant: false
  rs_layernorm: true
  history: 1
  target: velocity
  input_noise: 0.0
  hidden: 64
  heads: 4
  blocks: 4
  ffn: 128
