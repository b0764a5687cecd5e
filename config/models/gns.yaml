# GNS baseline: encode-process-decode with explicit edge MLPs, 4 message-passing
# steps, latent 128; same data, inputs, noise, schedule and budget as TIE+.
# Train: train --config config/models/gns.yaml --data data/<domain> out=runs/<domain>_gns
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
  gns_latent: 128
