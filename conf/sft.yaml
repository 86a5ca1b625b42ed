# sft: train the tiny stand-in Alpamayo on the synthetic world (stage 1 VLM CE, stage 2 expert FM).
defaults:
  - paths: default
  - hydra: default
  - model: tiny
  - data: synthetic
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

data:
  # 64 clips (58 for training) let stage 1 memorise its clips: train CoC CE 0.04 against 0.23
  # held out, greedy CoC 0.8 on training windows and 0.4 on held-out ones. With 192, stage 1's
  # 9600 windows are under half an epoch of ~20k and the held-out split has 16 clips with eval windows, not 9.
  num_clips: 192
  # reused across runs: prepare skips the work when an identical prepare already ran here
  prepared_dir: ${paths.cache_dir}/prepared/${data.source}-n${data.num_clips}-s${data.seed}

trainer:
  max_steps: 2400

sft:
  stage1_fraction: 0.5  # stage 1 = the first half of trainer.max_steps
  future_tokens: true  # stage 1 also predicts the discrete future path, as Alpamayo's stage 1
  future_loss_weight: 1.0  # stage-1 loss = CE(CoC span) + w * CE(future path), each a per-token mean
  stage1: {lr: 3.0e-3, weight_decay: 0.01, warmup: 50}
  stage2: {lr: 2.0e-3, weight_decay: 0.0, warmup: 50}

eval:
  max_windows_per_clip: 12
  max_windows: null
  batch_size: 16
  num_samples: 6
  num_steps: null  # model.diffusion.num_inference_steps
  max_new_tokens: 24  # the longest CoC is 20 words
