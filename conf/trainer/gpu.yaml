# One GPU: bf16 autocast over fp32 master weights (trainer=gpu).
defaults:
  - default

accelerator: gpu
devices: 1
precision: bf16-mixed
