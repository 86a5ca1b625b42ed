# @package _global_
# CPU smoke test of sft on the tiny stand-in: both stages for a few steps, then the report.
#   python -m flashdrive_train sft experiment=sft/smoke
trainer: {max_steps: 6}
data: {num_clips: 4, batch_size: 2, world: {duration_s: 10.0}}
eval_data: {num_clips: 2}
sft: {stage1: {warmup: 1}, stage2: {warmup: 1}}
eval: {max_windows: 4, num_samples: 2, max_new_tokens: 8}
