# Run and sweep directories under ${paths.log_dir}/<job>/.
run:
  dir: ${paths.log_dir}/${job}/runs/${now:%Y-%m-%d}_${now:%H-%M-%S}
sweep:
  dir: ${paths.log_dir}/${job}/multiruns/${now:%Y-%m-%d}_${now:%H-%M-%S}
  subdir: ${hydra:job.num}
job:
  chdir: false
# every multirun ends with one table of its jobs' results (<sweep dir>/summary.md, summary.json)
callbacks:
  sweep_summary:
    _target_: flashdrive_train.sweep.SweepSummary
# Hydra's log file keeps everything; the console shows Lightning's, rich's and our own messages
# once each (Lightning logs to the console through its own handler).
job_logging:
  root:
    handlers: [file]
  loggers:
    flashdrive_train:
      level: INFO
      handlers: [console, file]
      propagate: false
