# velocity: how much the expert's velocity changes from one Euler step to the next, on held-out windows,
# and which steps adaptive-step flow matching may reuse for a given tolerance (PNG + JSON + table).
defaults:
  - paths: default
  - hydra: default
  - model: tiny
  - data: synthetic
  - eval_data: ${data}  # the clips held-out reports score (conf/eval_data/): synthetic, or held_out for data=physical_ai_av
  - logger: none  # logger=csv|wandb records the config, the report's figures, tables and PNGs
  - _self_
  - optional experiment: null
  - debug: null

job: velocity
seed: 0
base: null  # checkpoint dir; null = the tiny base (built by sft the first time)
backbone: null  # a release base's backbone folder; null = its vlm_name_or_path as a folder or in the HF cache
base_sft_overrides: []

velocity:
  num_steps: 8  # the paper's adaptive grid
  tolerances: [0.02, 0.05, 0.1]  # mean ||v_j - v_anchor|| / ||v_anchor|| a reused step may cost
  paper_reuse: [3, 4, 5, 6]  # scored alongside the proposals

eval:
  max_windows_per_clip: 6
  max_windows: 48
  batch_size: 16
  num_samples: 6
  max_new_tokens: 24
