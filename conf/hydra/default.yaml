# Run and sweep directories under ${paths.log_dir}/<job>/.
run:
  dir: ${paths.log_dir}/${job}/runs/${now:%Y-%m-%d}_${now:%H-%M-%S}
sweep:
  dir: ${paths.log_dir}/${job}/multiruns/${now:%Y-%m-%d}_${now:%H-%M-%S}
  subdir: ${hydra:job.num}
job:
  chdir: false
  # hydra.job.override_dirname: the run's name in its loggers (jobs/logs.py); where files lie and which
  # logger records it are not what a run is
  config:
    override_dirname:
      kv_sep: "="
      item_sep: ","
      exclude_keys:
        - logger
        - paths.root_dir
        - paths.log_dir
        - paths.output_dir
        - paths.cache_dir
        - data.root
        - data.prepared_dir
        - data.prepared_root
        - base
        - backbone
        - ckpt_path
        - streaming_ft  # eval's export folder (the streaming_ft job has no plain `streaming_ft=` key)
        - drafter  # eval's export folder
        - drafter.offline_cache
# every multirun ends with one table of its jobs' results (<sweep dir>/summary.md, summary.json)
callbacks:
  sweep_summary:
    _target_: flashdrive_train.sweep.SweepSummary
  # a run dir holding another run is refused before Hydra writes .hydra/ into it (jobs/rundir.py)
  claim_run_dir:
    _target_: flashdrive_train.jobs.rundir.ClaimRunDirFirst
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
