# @package _global_
# FlashDrive's streaming fine-tune of Alpamayo 1.5-10B's action expert, the paper's settings: rollout
# L 5..17, AdamW lr 1e-5 (wd 1e-4, none on biases/norms), cosine after 1000 warm-up steps, grad clip
# 1.0, 5 epochs, batch 32 (the authors' v1.5 config). Needs a local checkpoint and dataset:
# The job prepares the data on first use; to prepare ahead (the job then finds the same folder):
#   python -m flashdrive_train prepare model=alpamayo1_5 data=physical_ai_av data.root=/data/PhysicalAI-AV
# then:
#   python -m flashdrive_train streaming_ft experiment=streaming_ft/alpamayo1_5 base=/ckpt/Alpamayo-1.5-10B data.root=/data/PhysicalAI-AV
# Batch: rollout samples per GPU, as the authors' per-rank DataLoader counts them
# (v1.5: 32 per GPU on 8 GPUs = 256 per optimizer step);
# trainer=fsdp (from streaming_ft/paper) runs 8 GPUs.
# Per GPU (`describe model=alpamayo1_5 job=streaming_ft`): ~107 GiB at batch 32
# under DDP; as configured (FSDP of the expert layers over 8 GPUs, SHARD_GRAD_OP, + activation
# checkpointing of the expert) ~58 GiB, its peak the CoC decode (two KV caches).
defaults:
  - streaming_ft/paper
  - override /model: alpamayo1_5
  - override /data: physical_ai_av
  - override /logger: wandb

required:  # the job refuses to start without these
  base: a local Alpamayo checkpoint directory (config.json + safetensors shards)
  data.root: a local PhysicalAI-AV copy (the dataset's own download layout or a Hugging Face cache)
model:
  dtype: bfloat16  # frozen parts loaded straight into bf16; trained parts keep fp32 masters
data:
  batch_size: 32
trainer:
  max_steps: -1
  max_epochs: 5
  precision: bf16-mixed
