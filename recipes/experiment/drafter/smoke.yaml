# @package _global_
# CPU smoke test of the drafter job on the tiny stand-in: a few steps, one closed-loop validation.
#   python -m flashdrive_train drafter experiment=drafter/smoke
base_sft_overrides: [experiment=sft/smoke]
trainer: {max_steps: 4, val_check_interval: 4}
data: {num_clips: 4, batch_size: 2, world: {duration_s: 10.0}}
eval_data: {num_clips: 2}
drafter: {decode: {max_new_tokens: 8}, optimizer: {warmup: 1}}
eval: {max_windows: 4, windows_per_clip: 2, max_new_tokens: 8}
