# Lightning Trainer arguments, passed through as written (trainer.max_steps=..., trainer.devices=...).
# precision "auto": 32-true on CPU, bf16-mixed (fp32 master weights) on GPU.
accelerator: auto
devices: 1
num_nodes: 1
strategy: auto  # presets: trainer=gpu | ddp | fsdp (fsdp_shard_grad_op, jobs/sharding.py)
precision: auto
max_steps: 1000
max_epochs: -1
log_every_n_steps: 10
val_check_interval: null
check_val_every_n_epoch: null
num_sanity_val_steps: 0
gradient_clip_val: 1.0
accumulate_grad_batches: 1  # batches per optimizer step: the global batch is data.batch_size x this x GPUs
deterministic: false
enable_model_summary: false  # the callbacks group adds RichModelSummary
use_distributed_sampler: false  # our batch samplers shard across ranks themselves
