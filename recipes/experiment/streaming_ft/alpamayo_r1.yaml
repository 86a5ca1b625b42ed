# @package _global_
# The same fine-tune for Alpamayo-R1-10B: the authors' v1 config differs only in batch 16; rollout
# L 5..17, AdamW lr 1e-5, cosine after 1000 warm-up steps, 5 epochs.
# The job prepares the data on first use; to prepare ahead (the job then finds the same folder):
#   python -m flashdrive_train prepare model=alpamayo_r1 data=physical_ai_av data.root=/data/PhysicalAI-AV
# then:
#   python -m flashdrive_train streaming_ft experiment=streaming_ft/alpamayo_r1 base=/ckpt/Alpamayo-R1-10B data.root=/data/PhysicalAI-AV
# Batch: rollout samples per GPU, as the authors' per-rank DataLoader counts them
# (v1: 16 per GPU on 8 GPUs = 128 per optimizer step);
# trainer=fsdp (from streaming_ft/paper) runs 8 GPUs.
# Per GPU (`describe model=alpamayo_r1 job=streaming_ft`): ~83 GiB at batch 16
# under DDP; as configured (FSDP of the expert layers over 8 GPUs, SHARD_GRAD_OP, + activation
# checkpointing of the expert) ~43 GiB.
defaults:
  - streaming_ft/paper
  - override /model: alpamayo_r1
  - override /data: physical_ai_av
  - override /logger: wandb

required:  # the job refuses to start without these
  base: a local Alpamayo checkpoint directory (config.json + safetensors shards)
  data.root: a local PhysicalAI-AV copy (the dataset's own download layout or a Hugging Face cache)
model:
  dtype: bfloat16  # frozen parts loaded straight into bf16; trained parts keep fp32 masters
data:
  batch_size: 16
trainer:
  max_steps: -1
  max_epochs: 5
  precision: bf16-mixed
