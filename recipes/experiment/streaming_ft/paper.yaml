# @package _global_
# The FlashDrive authors' expert fine-tune (their configs/train_expert.yaml): AdamW
# lr 1e-5, betas (0.9, 0.999), eps 1e-8, weight decay 1e-4 (none on biases and norms), cosine with
# 1000 warm-up steps, grad clip 1.0, L in [5, 17], sampled CoC at the last step (T 0.6, top-p 0.98).
# Their total is 5 epochs of their loader; set trainer.max_steps for your data.
#   python -m flashdrive_train streaming_ft experiment=streaming_ft/paper base=/ckpt/Alpamayo-R1-10B \
#     data=physical_ai_av data.root=/data/PhysicalAI-AV trainer.max_steps=...
streaming_ft:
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
