# drafter: train a DFlash block-diffusion drafter on the frozen target's own greedy CoC.
# Hidden states are captured online from the target inside the job; a block is anchored on each CoC
# token, its context the tapped hidden states of the `drafter.context_len` tokens before the anchor.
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

job: drafter
seed: 0
summary_metrics: [tau, tau_ceiling, tau_ratio, decode_speedup]  # a sweep's summary table columns
ckpt_path: null
# an exact resume needs the checkpoint's data, model, seed, batch and world settings; the keys (or
# sections) listed here may differ, e.g. [data.batch_size] (the resume is then not exact)
resume_allow_changes: []
base: null  # the target checkpoint dir; null = the tiny base (built by sft the first time)
backbone: null  # a release base's backbone folder; null = its vlm_name_or_path as a folder or in the HF cache
base_sft_overrides: []
block: 8  # the block size: the drafter, its training blocks and the export all read this one key

data:
  batch_size: 8  # windows per step; every CoC token of each is an anchor

trainer:
  max_steps: 600
  val_check_interval: 200  # closed-loop τ on held-out windows every n steps; the best τ is exported
  check_val_every_n_epoch: null

drafter:
  num_hidden_layers: 2
  context_len: 8
  target_layer_ids: []  # empty: DFlash's even spread (every layer of a target shallower than 8)
  # the MASK token: one of the special tokens no prompt uses (Alpamayo 1.5's <|_padding_k|>; R1's
  # names here), so runtimes embed it with the target's own table (model/drafter.py MASK_TOKEN_KEYS)
  mask_token: image_pre_tkn
  gamma: null  # position-weight decay exp(-(k-1)/gamma); null: 4 for block 8, 7 for block 16, block/2 else
  # the target prefill contexts are captured under: full (the authors') or streaming (as served:
  # `rollout` windows streamed, the last one captured). The real-run recipes train on streaming
  # (the authors trained on full-prefill contexts and served streaming ones, a mismatch)
  context: full
  rollout: [2, 5]
  offline_cache: null  # a folder: captured blocks are kept there (datasets shards) and reused by later runs
  decode: {max_new_tokens: 24}  # the target's CoC, greedy as it is served
  # blocks per window and step, drawn uniformly from its CoC anchors (SpecForge's num_anchors);
  # null: every CoC token anchors a block
  num_anchors: null
  # blocks per cross-entropy chunk: the head's [chunk, block-1, vocab] logits are recomputed in
  # backward one chunk at a time, so the full logits never exist; null: all blocks at once
  loss_chunk: null
  activation_checkpointing: false  # recompute the drafter layers' activations in backward
  optimizer: {lr: 3.0e-3, weight_decay: 0.01, warmup: 30}

eval:  # closed-loop draft + verify against the frozen target on windows of the eval set (eval_data)
  # at every validation (the best τ is kept): the first 8 clips' windows; null: every clip's
  max_windows: 48
  windows_per_clip: 6
  max_new_tokens: 24
  context: null  # the contexts drafted under: full, streaming, or null for drafter.context's
  rollout: 5  # under streaming: the drafted window is the last of this many streamed ones
