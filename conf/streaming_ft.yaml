# streaming_ft: teach the action expert to act on the streaming cache (FlashDrive's rollout fine-tune).
# A sample is L consecutive windows: a full prefill, L-2 no-grad streaming steps, then a streaming step,
# the frozen VLM's CoC decoding and the expert's flow-matching loss with gradient. The VLM stays frozen.
# The paper's recipe: experiment=streaming_ft/paper.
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
  - optional sweep: null  # recipes/sweep/*: multirun presets
  - debug: null

job: streaming_ft
seed: 0
summary_metrics: [full_base.minade_1, streaming_base.minade_1, streaming_ft.minade_1, streaming_ft.minade_6, summary.recovered_fraction_minade_1]
ckpt_path: null  # resume from a Lightning .ckpt
# an exact resume needs the checkpoint's data, model, seed, batch and world settings; the keys (or
# sections) listed here may differ, e.g. [data.batch_size] (the resume is then not exact)
resume_allow_changes: []
base: null  # checkpoint dir to start from (config.json + safetensors + tokenizer.json); null = the tiny base
backbone: null  # a release base's backbone folder; null = its vlm_name_or_path as a folder or in the HF cache
base_sft_overrides: []  # sft overrides used to build the tiny base (cached per distinct list)

data:
  batch_size: 8

trainer:
  max_steps: 240  # from an empty cache, base build + this job stay under 10 minutes on 2 cores
  gradient_clip_val: 1.0

streaming_ft:
  rollout: [5, 9]  # L drawn per batch from [lo, hi] (paper: 5..17); the tiny world's staleness saturates by 5
  decode: {temperature: 0.0, top_p: 0.98, max_new_tokens: 24}  # the frozen VLM's CoC at the last step
  # 2e-5 on the tiny base (3 layers, world v6): streaming_ft minADE_1 -0.018 m against the base
  # expert on the same streamed windows; 2e-4 moved it +0.108 m (worse), with no streaming gap to close.
  # World v7, 160 clips no job trained on: no streaming gap (-0.034 +- 0.028 m), and 2e-5 x 240 steps
  # gains +0.138 +- 0.029 m minADE_1 over the base expert on the streaming cache
  optimizer: {lr: 2.0e-5, weight_decay: 1.0e-4, betas: [0.9, 0.999], eps: 1.0e-8}
  warmup: 20  # steps of linear warm-up, then cosine to 0.1x
  # recompute each expert layer's activations in backward, keeping only its input (the real recipes:
  # true; `describe job=streaming_ft` shows what it saves)
  activation_checkpointing: false
  # on a base trained for guidance over navigation (1.5, config.json use_classifier_free_guidance): the
  # share of samples that train with the route span removed, so the expert keeps both conditions the
  # guided sampler blends (jobs/nav_rollouts.py; NVIDIA's public recipes drop none). Ignored elsewhere.
  nav_drop: 0.5

eval:  # the eval set's clips (eval_data) streamed in lockstep; full recompute vs streaming (base / fine-tuned expert)
  max_clips: null  # null: every clip of the eval set (eval_data.num_clips); a number: its first n
  steps: 12  # consecutive windows per clip (1.2 s): 6 scored (every 2), 4 of them after warm-up
  warmup: 4  # streaming steps before the windows the summary counts (the by-step curve starts at the full prefill)
  every: 2  # score every n-th window, counting from the full prefill
  num_samples: 6
  num_steps: null  # model.diffusion.num_inference_steps
  max_new_tokens: 24
