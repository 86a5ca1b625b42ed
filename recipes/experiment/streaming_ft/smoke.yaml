# @package _global_
# CPU smoke test of the whole job on the tiny stand-in: a few real steps (not fast_dev_run, so the
# scheduler, checkpointing and the report run as in a real job), a handful of clips, a short report.
#   python -m flashdrive_train streaming_ft experiment=streaming_ft/smoke
base_sft_overrides: [experiment=sft/smoke]
trainer: {max_steps: 4, val_check_interval: null}
data: {num_clips: 4, batch_size: 2, world: {duration_s: 10.0}}
eval_data: {num_clips: 2}
streaming_ft: {rollout: [3, 4], warmup: 1}
eval: {steps: 6, warmup: 2, every: 2, num_samples: 2, max_clips: 1, max_new_tokens: 8}
