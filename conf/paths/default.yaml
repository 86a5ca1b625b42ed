# Every path a job writes or reads derives from here (Hydra does not chdir; relative paths would
# resolve against the launch directory). The CLI sets FLASHDRIVE_ROOT to the launch directory when it
# is unset, so saved configs hold absolute paths; no `hydra:` interpolation here, because Hydra's
# sweepers resolve the sweep dir (under log_dir) before the Hydra config exists.
root_dir: ${oc.env:FLASHDRIVE_ROOT,.}
log_dir: ${paths.root_dir}/logs
output_dir: ${hydra:runtime.output_dir}
cache_dir: ${oc.env:FLASHDRIVE_CACHE,${oc.env:HOME,/tmp}/.cache/flashdrive_train}
