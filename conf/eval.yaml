# eval: the paper's Table 1 on held-out clips. Each row is one set of engine switches; every row runs the
# same clips, steps and noise. Latency: per stage, first trajectory, warm-up steps excluded; speedups
# against the first row on CPU, milliseconds too on a GPU.
defaults:
  - paths: default
  - hydra: default
  - model: tiny
  - data: synthetic
  - eval_data: ${data}  # the clips held-out reports score (conf/eval_data/): synthetic, or held_out for data=physical_ai_av
  - logger: none  # logger=csv|wandb records the config, the report's figures, tables and PNGs
  - _self_
  # after _self_: these override the job's own values
  - optional experiment: null
  - debug: null

job: eval
seed: 0
summary_metrics: [rows.baseline.minade_1, rows.all.minade_1, rows.all.speedup.total]
device: auto  # auto: cuda when available
base: null  # checkpoint dir; null = the tiny base (built by sft the first time)
backbone: null  # a release base's backbone folder; null = its vlm_name_or_path as a folder or in the HF cache
streaming_ft: null  # a streaming_ft export, overlaid on base in the streaming rows; null = the tiny one (built once)
drafter: null  # a drafter export for the speculative rows; null = the tiny one (built once)
base_sft_overrides: []
streaming_ft_overrides: ${base_sft_overrides}  # overrides of the cached streaming_ft / drafter builds
drafter_overrides: ${base_sft_overrides}

engine:
  num_steps: null  # plain Euler steps; null = model.diffusion.num_inference_steps (Alpamayo: 10)
  adaptive: {num_steps: 8, reuse: [3, 4, 5, 6]}  # the paper's schedule: steps 3-6 reuse step 2's velocity
  compile_mode: auto  # torch.compile mode; auto = max-autotune (CUDA graphs) on CUDA, default on CPU
  dtype: auto  # weights and activations: auto = bfloat16 on CUDA (the release's), model.dtype elsewhere (float32)
  quant_group_size: 32  # input channels per 4-bit weight scale, for a row with quant: w4a8 / w4a8_reference
  cache_bucket: 32  # compiled rows read the decode cache in buckets of this many slots: one CUDA graph per bucket
  guidance_weight: null  # a guidance row's w in (1 - w) v_uncond + w v_cond; null = config.json's inference_guidance_weight
  noise_temperature: 1.0  # the flow-matching start is noise * this (Alpamayo 1.5's diffusion temperature)

eval:
  max_clips: 4  # the eval set's first clips (eval_data); null: all (6 rows x 20 steps each: slow on CPU)
  steps: 20  # consecutive windows per clip
  warmup: 4  # steps per clip run but not scored
  # whole clips (the first ones) each row runs unscored before scoring: torch.compile recompiles for a
  # path first taken late in a clip; on the tiny speculative row one such 3 s step (clip 0, step 12)
  # was 80% of its mean decode time and read as a 0.1-0.6x "speed-up"
  warmup_clips: 1
  num_samples: 6
  max_new_tokens: 24  # the longest tiny-world CoC is 20 words (Alpamayo: 128)

# the paper's ablation: the baseline, system optimisations, each technique on top of them, all together.
# A row may also set quant: int8 | w4a8 | w4a8_reference (inference/quant.py), e.g. the paper's last row:
# +rows.all_w4a8='{fused: true, compile: true, streaming: true, speculative: true, adaptive_steps: true, quant: w4a8}'
# A row may set guidance: true on an Alpamayo 1.5 model trained for classifier-free guidance over the
# navigation text (config.json diffusion_cfg.use_classifier_free_guidance) whose eval data has nav_text:
# +rows.guided='{fused: true, compile: true, guidance: true}' engine.guidance_weight=1.5
rows:
  baseline: {}
  system: {fused: true, compile: true}
  streaming: {fused: true, compile: true, streaming: true}
  speculative: {fused: true, compile: true, speculative: true}
  adaptive_steps: {fused: true, compile: true, adaptive_steps: true}
  all: {fused: true, compile: true, streaming: true, speculative: true, adaptive_steps: true}
