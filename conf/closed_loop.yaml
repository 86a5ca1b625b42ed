# closed_loop: engine rows drive the synthetic world in the loop (flashdrive_train.sim); each
# episode starts at a held-out clip's first window; AlpaSim's metrics per episode, mean over episodes.
#   python -m flashdrive_train closed_loop closed_loop.steps=10 ~rows.all
defaults:
  - paths: default
  - hydra: default
  - model: tiny
  - data: synthetic
  - eval_data: ${data}  # the clips held-out reports score (conf/eval_data/): synthetic, or held_out for data=physical_ai_av
  - sim: default
  - logger: none  # logger=csv|wandb records the config, the table and its figures
  - _self_
  - optional experiment: null
  - debug: null

job: closed_loop
seed: 0
summary_metrics: [rows.baseline.metrics.collision_any, rows.baseline.metrics.progress]
device: auto  # auto: cuda when available
base: null  # checkpoint dir; null = the tiny base (built by sft the first time)
backbone: null
streaming_ft: null  # a streaming_ft export for the streaming rows; null = the tiny one (built once)
drafter: null  # a drafter export for the speculative rows; null = the tiny one (built once)
base_sft_overrides: []
streaming_ft_overrides: ${base_sft_overrides}
drafter_overrides: ${base_sft_overrides}

engine:
  num_steps: null  # plain Euler steps; null = model.diffusion.num_inference_steps
  adaptive: {num_steps: 8, reuse: [3, 4, 5, 6]}
  compile_mode: auto
  dtype: auto  # weights and activations: auto = bfloat16 on CUDA (the release's), model.dtype elsewhere (float32)
  quant_group_size: 32  # input channels per 4-bit weight scale, for a row with quant: w4a8 / w4a8_reference
  cache_bucket: 32  # compiled rows read the decode cache in buckets of this many slots: one CUDA graph per bucket
  guidance_weight: null  # a guidance row's w in (1 - w) v_uncond + w v_cond; null = config.json's inference_guidance_weight
  noise_temperature: 1.0  # the flow-matching start is noise * this (Alpamayo 1.5's diffusion temperature)

closed_loop:
  max_clips: 4  # the eval set's first clips (eval_data), one episode each; null: all
  steps: 40  # 4 s at 10 Hz
  warmup: 4  # steps per episode driven and scored by the metrics, but left out of the latency (compilation)
  plot_episodes: 4  # episodes drawn in closed_loop_paths.png
  max_new_tokens: 24

rows:
  baseline: {}
  all: {fused: true, compile: true, streaming: true, speculative: true, adaptive_steps: true}
