# Run and sweep directories under ${paths.log_dir}/<job>/.
run:
  dir: ${paths.log_dir}/${job}/runs/${now:%Y-%m-%d}_${now:%H-%M-%S}
sweep:
  dir: ${paths.log_dir}/${job}/multiruns/${now:%Y-%m-%d}_${now:%H-%M-%S}
  subdir: ${hydra:job.num}
job:
  chdir: false
# Hydra's log file keeps everything; the console shows Lightning's and rich's output only once.
job_logging:
  root:
    handlers: [file]
