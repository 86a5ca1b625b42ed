# WANDB_MODE=offline works as is; each job of a sweep gets its own run (finished at job end).
wandb:
  _target_: lightning.pytorch.loggers.WandbLogger
  project: flashdrive_train
  name: ${job}-${now:%Y%m%d-%H%M%S}
  save_dir: ${paths.output_dir}
  offline: false
  log_model: false
  job_type: ${job}
