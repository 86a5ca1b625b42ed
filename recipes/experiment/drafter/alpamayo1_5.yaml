# @package _global_
# The authors' DFlash drafter for Alpamayo 1.5-10B (their dflash/run_training.sh): 2 draft
# layers, block 8, tapped target layers [24, 30, 31, 32, 34] of 36, context 8, prefix-weighted CE with
# gamma 3, AdamW (wd 0.01) at 3e-4 per GPU (2.4e-3 on their 8), 10% warm-up then cosine, clip 1.0,
# batch 64 per GPU, 15 epochs. Block 16: experiment=drafter/alpamayo1_5_b16.
# The job prepares the data on first use; to prepare ahead (the job then finds the same folder):
#   python -m flashdrive_train prepare model=alpamayo1_5 data=physical_ai_av data.root=/data/PhysicalAI-AV
# then:
#   python -m flashdrive_train drafter experiment=drafter/alpamayo1_5 base=/ckpt/Alpamayo-1.5-10B data.root=/data/PhysicalAI-AV
# Batch: the authors' 64 per GPU are offline *blocks* (one anchor each, shuffled over all captured
# samples), 512 per optimizer step on their 8 GPUs. Here a step captures 8 windows per GPU online
# and trains num_anchors=8 blocks drawn from each window's CoC anchors: 64 blocks per GPU (fewer
# where a CoC has under 8 tokens), 512 on trainer=ddp's 8 GPUs.
# Per GPU (`describe model=alpamayo1_5 job=drafter`): ~41 GiB as configured
# (DDP + activation checkpointing, 64 blocks, cross-entropy in chunks of 16); every CoC anchor of
# 64 windows (the authors' 64 read as windows) with the logits whole would take ~435 GiB.
defaults:
  - override /model: alpamayo1_5
  - override /data: physical_ai_av
  - override /logger: wandb
  - override /trainer: ddp

required:  # the job refuses to start without these
  base: a local Alpamayo checkpoint directory (config.json + safetensors shards)
  data.root: a local PhysicalAI-AV copy (the dataset's own download layout or a Hugging Face cache)
model:
  dtype: bfloat16  # the frozen target loaded straight into bf16; the drafter keeps fp32 masters
block: 8
data:
  batch_size: 8  # windows per GPU and step
trainer:
  max_steps: -1
  max_epochs: 15
  gradient_clip_val: 1.0
  precision: bf16-mixed
  val_check_interval: 1.0
  check_val_every_n_epoch: 1
drafter:
  num_hidden_layers: 2
  context_len: 8
  # contexts captured under the streaming state, as the engine serves them to the drafter (the
  # authors trained on full-prefill contexts but served streaming ones, a mismatch)
  context: streaming
  target_layer_ids: [24, 30, 31, 32, 34]
  gamma: 3
  num_anchors: 8  # blocks per window and step: 8 windows x 8 = the authors' 64 blocks per GPU
  loss_chunk: 16  # blocks per cross-entropy chunk: the [blocks, block-1, vocab] logits never exist whole
  activation_checkpointing: true
  optimizer: {lr: 2.4e-3, weight_decay: 0.01, warmup: 0.1}
  decode: {max_new_tokens: 256}
eval:
  max_new_tokens: 128
