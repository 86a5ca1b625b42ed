# @package _global_
# The FlashDrive authors' expert fine-tune (their configs/train_expert.yaml): AdamW
# lr 1e-5, betas (0.9, 0.999), eps 1e-8, weight decay 1e-4 (none on biases and norms), cosine with
# 1000 warm-up steps, grad clip 1.0, L in [5, 17], sampled CoC at the last step (T 0.6, top-p 0.98).
# Their total is 5 epochs of their loader; set trainer.max_steps for your data.
#   python -m flashdrive_train streaming_ft experiment=streaming_ft/paper base=/ckpt/Alpamayo-R1-10B \
#     data=physical_ai_av data.root=/data/PhysicalAI-AV trainer.max_steps=...
# Batch: the authors' data.batch_size counts rollout samples (L consecutive windows, one loss each)
# per GPU (each torchrun rank builds its own DataLoader); v1 (R1) 16 per GPU on 8 GPUs = 128 per
# optimizer step, no accumulation. Here the same: 16 per GPU on trainer=fsdp's 8 GPUs.
# Per GPU (`describe model=alpamayo_r1 job=streaming_ft recipe=streaming_ft/paper`): ~83 GiB under
# DDP; as configured (FSDP of the expert layers over 8 GPUs, SHARD_GRAD_OP, + activation
# checkpointing of the expert) ~43 GiB.
defaults:
  - override /trainer: fsdp
model:
  dtype: bfloat16  # frozen parts loaded straight into bf16; trained parts keep fp32 masters
streaming_ft:
  activation_checkpointing: true
  rollout: [5, 17]
  decode: {temperature: 0.6, top_p: 0.98, max_new_tokens: 256}
  optimizer: {lr: 1.0e-5, weight_decay: 1.0e-4, betas: [0.9, 0.999], eps: 1.0e-8}
  warmup: 1000
trainer:
  gradient_clip_val: 1.0
data:
  batch_size: 16
  per_clip_cap: 150  # the paper's <=150 samples per clip
eval:
  max_new_tokens: 128
