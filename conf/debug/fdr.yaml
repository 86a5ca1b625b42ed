# @package _global_
# One fast step of every loop on a few clips: does the whole job run?
trainer:
  fast_dev_run: 1
data:
  num_clips: 3
  world: {duration_s: 10.0}
eval:
  max_windows: 4
  num_samples: 2
