# sft: train the tiny stand-in Alpamayo on the synthetic world (stage 1 VLM CE, stage 2 expert FM).
defaults:
  - paths: default
  - hydra: default
  - model: tiny
  - data: synthetic
  - eval_data: ${data}  # the clips held-out reports score (conf/eval_data/): synthetic, or held_out for data=physical_ai_av
  - trainer: default
  - logger: csv
  - callbacks: default
  - _self_
  # after _self_: these override the job's own values
  - optional experiment: null
  - debug: null

job: sft
seed: 0
summary_metrics: [minade_1, minade_6, cv_ade, coc_token_accuracy]  # a sweep's summary table columns
ckpt_path: null  # resume from a Lightning .ckpt (e.g. <run dir>/checkpoints/last.ckpt)
# an exact resume needs the checkpoint's data, model, seed, batch and world settings; the keys (or
# sections) listed here may differ, e.g. [data.batch_size] (the resume is then not exact)
resume_allow_changes: []

trainer:
  max_steps: 2400

sft:
  stage1_fraction: 0.5  # stage 1 = the first half of trainer.max_steps
  # Alpamayo's stage 1 also predicts the discrete future path (128 more tokens per window). Off here:
  # it made stage-1 steps ~40% dearer for no gain in CoC accuracy (0.547 with, 0.530 without, 2 layers),
  # and that time buys the tiny's third layer; stage 2 trains the expert for the trajectory
  future_tokens: false
  future_loss_weight: 1.0  # stage-1 loss = CE(CoC span) + w * CE(future path), each a per-token mean
  stage1: {lr: 3.0e-3, weight_decay: 0.01, warmup: 50}
  stage2: {lr: 2.0e-3, weight_decay: 0.0, warmup: 50}

export:
  # also write the VLM as a transformers Qwen3-VL folder, <export>/hf_vlm (config, safetensors,
  # tokenizer with chat template, preprocessor_config.json): Qwen3VLForConditionalGeneration and
  # AutoProcessor open it
  hf_vlm: false

eval:
  max_windows_per_clip: 4  # x 48 eval-set clips = 192 windows, what 16 held-out clips x 12 gave
  max_windows: null
  batch_size: 16
  num_samples: 6
  num_steps: null  # model.diffusion.num_inference_steps
  max_new_tokens: 24  # the longest CoC is 20 words
  plot_windows: 4  # the first held-out windows drawn in trajectories.png (0: no trajectory plot)
