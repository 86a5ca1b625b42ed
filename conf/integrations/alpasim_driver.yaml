# The AlpaSim driver plugin's settings (flashdrive_train/integrations/alpasim). AlpaSim's driver config
# names a YAML file of these keys in model.checkpoint_path; that file is merged over this one, so it
# needs only `base` and what it changes. docs/closed_loop.md shows a driver config.
base: ???  # base checkpoint folder (with its tokenizer.json): a release folder or an sft export
backbone: null  # a release base's backbone folder; null = its vlm_name_or_path as a folder or in the HF cache
dtype: null  # null = auto: bfloat16 on CUDA, float32 elsewhere (inference.engine.engine_dtype)
streaming_ft: null  # a streaming_ft export overlaid on base; needed with switches.streaming (as eval's rows)
drafter: null  # a drafter export; needed with switches.speculative
switches: {}  # any of streaming, speculative, adaptive_steps, fused, compile, quant (eval's row switches)
engine:  # as eval's engine section
  num_steps: null  # plain Euler steps; null = model.diffusion.num_inference_steps (Alpamayo: 10)
  adaptive: {num_steps: 8, reuse: [3, 4, 5, 6]}  # the paper's schedule: steps 3-6 reuse step 2's velocity
  compile_mode: auto  # torch.compile mode; auto = max-autotune (CUDA graphs) on CUDA, default on CPU
  quant_group_size: 32  # input channels per 4-bit weight scale (switches.quant: w4a8)
  cache_bucket: 32  # compiled rows read the decode cache in buckets of this many slots: one CUDA graph per bucket
  noise_temperature: 1.0  # the flow-matching start is noise * this (Alpamayo 1.5's diffusion temperature)
  max_new_tokens: 128  # the CoC's token budget (Alpamayo's)
num_samples: 1  # flow-matching draws per call; AlpaSim drives draw 0, seeded by its inference_seed
