# FSDP of the trained layers over one node's GPUs (trainer=fsdp; jobs/sharding.py TrainedPartsFSDP):
# each trained decoder layer (the expert's, the drafter's) is a unit, gradients and AdamW state are
# sharded over the ranks (SHARD_GRAD_OP, like the authors' DeepSpeed ZeRO-2), the frozen VLM or
# target is replicated. trainer.strategy=fsdp_full_shard also re-gathers the layers in backward.
defaults:
  - default

accelerator: gpu
devices: 8
num_nodes: 1
strategy: fsdp_shard_grad_op
precision: bf16-mixed
