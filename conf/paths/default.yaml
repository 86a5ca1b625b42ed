# Every path a job writes or reads derives from here (Hydra does not chdir; relative paths would
# resolve against the launch directory).
root_dir: ${oc.env:FLASHDRIVE_ROOT,${hydra:runtime.cwd}}
log_dir: ${paths.root_dir}/logs
output_dir: ${hydra:runtime.output_dir}
cache_dir: ${oc.env:FLASHDRIVE_CACHE,${oc.env:HOME,/tmp}/.cache/flashdrive_train}
