# Data parallel over one node's GPUs (trainer=ddp): every rank holds the whole model, its gradients
# and AdamW state. trainer.devices / trainer.num_nodes for other clusters.
defaults:
  - default

accelerator: gpu
devices: 8
num_nodes: 1
strategy: ddp
precision: bf16-mixed
