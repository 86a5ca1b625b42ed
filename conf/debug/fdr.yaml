# @package _global_
# One fast step of every loop on a few clips: does the whole job run?
trainer:
  fast_dev_run: 1
data:
  num_clips: 3
  world: {duration_s: 10.0}
eval_data: {num_clips: 2}  # of data's world (10 s clips); ignored by eval_data=held_out
base_sft_overrides: [debug=fdr]  # jobs that start from the tiny base build (and cache) a debug one
eval:
  max_windows: 4  # sft
  num_samples: 2
  steps: 6  # streaming_ft
  warmup: 2
  max_clips: 2
  max_new_tokens: 8  # an untrained CoC never ends
  plot_windows: 1  # sft: the trajectory plot is drawn, for one window
