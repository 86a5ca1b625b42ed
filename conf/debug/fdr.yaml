# @package _global_
# One fast step of every loop on a few clips: does the whole job run?
trainer:
  fast_dev_run: 1
data:
  num_clips: 3
  world: {duration_s: 10.0}
# one clip of data's world (10 s): as many as the held-out split of 3 clips held (standard errors NaN)
eval_data: {num_clips: 1}
base_sft_overrides: [debug=fdr]  # jobs that start from the tiny base build (and cache) a debug one
eval:
  max_windows: 4  # sft
  num_samples: 2
  steps: 6  # streaming_ft
  warmup: 2
  max_clips: 2
  max_new_tokens: 8  # an untrained CoC never ends
  plot_windows: 1  # sft: the trajectory plot is drawn, for one window
