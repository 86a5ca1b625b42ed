# Run and sweep directories under ${paths.log_dir}/<job>/.
run:
  dir: ${paths.log_dir}/${job}/runs/${now:%Y-%m-%d}_${now:%H-%M-%S}
sweep:
  dir: ${paths.log_dir}/${job}/multiruns/${now:%Y-%m-%d}_${now:%H-%M-%S}
  subdir: ${hydra:job.num}
job:
  chdir: false
