#!/usr/bin/env bash
# Launch a job on several GPUs or nodes with one run dir shared by every rank (Hydra's default run dir
# is a timestamp, which ranks started a second apart would not agree on) and, under SLURM, by every
# requeue of the job: a job started in a run dir that holds its own unfinished run resumes from its
# newest checkpoint. Lightning's DDP picks the ranks up from torchrun's or SLURM's environment; rank 0
# alone writes the config and the export. The strategy is the recipe's (trainer=ddp | fsdp presets;
# the default `auto` is DDP over several devices): the launcher sets only the ranks and the run dir.
#
#   scripts/launch.sh torchrun GPUS JOB [overrides]    one node: GPUS processes (torchrun --standalone)
#   NNODES=N RDZV_ENDPOINT=host:port RUN_ID=name scripts/launch.sh torchrun GPUS JOB [overrides]
#                                                      run on each of N nodes: a c10d rendezvous at
#                                                      host:port; RUN_ID names the run (and its run dir)
#   scripts/launch.sh slurm GPUS JOB [overrides]       inside an allocation (scripts/slurm/train.sbatch):
#                                                      srun starts one task per GPU on every node
#
# e.g. scripts/launch.sh torchrun 8 streaming_ft experiment=streaming_ft/alpamayo1_5 base=/ckpt/A15 data.root=/data/pav
# Run dirs lie under ${paths.log_dir} (FLASHDRIVE_ROOT/logs, else ./logs): <job>/runs/<time> (one node),
# <job>/torchrun/<RUN_ID>, <job>/slurm/<job id>. RUN_DIR=... sets another; DRY_RUN=1 prints the command
# instead of running it; PYTHON=... the interpreter (default: .venv/bin/python if present, else python).
set -euo pipefail
mode=${1:?usage: launch.sh torchrun|slurm GPUS JOB [overrides]}
gpus=${2:?number of processes (GPUs) per node}
job=${3:?job name}
shift 3
python=${PYTHON:-$([ -x .venv/bin/python ] && echo .venv/bin/python || echo python)}

# A Hydra override value that reads back as "$1" exactly, whatever the path holds (jobs/rundir.py's
# override_value): quoted, with quotes, backslashes before a quote or the end, and "${" escaped.
hydra_quote() {
  local v=$1 out="" run="" c i
  for ((i = 0; i < ${#v}; i++)); do
    c=${v:i:1}
    if [ "$c" = '\' ]; then run+='\'; continue; fi
    if [ "$c" = "'" ]; then out+="$run$run\\'"
    elif [ "$c" = '$' ] && [ "${v:i+1:1}" = '{' ]; then out+="$run\\\$"
    else out+="$run$c"; fi
    run=""
  done
  printf "'%s'" "$out$run$run"
}

# the run dir: RUN_DIR as given, else one every rank and every restart of this run composes alike
run_dir_override() {
  if [ -n "${RUN_DIR:-}" ]; then echo "hydra.run.dir=$(hydra_quote "$RUN_DIR")"
  else echo "hydra.run.dir=\${paths.log_dir}/$job/$1"; fi
}

case "$mode" in
  torchrun)
    nnodes=${NNODES:-1}
    if [ "$nnodes" -gt 1 ]; then
      : "${RDZV_ENDPOINT:?multi-node torchrun needs RDZV_ENDPOINT=host:port (a node every node reaches)}"
      : "${RUN_ID:?multi-node torchrun needs RUN_ID=name: the same on every node (the rendezvous and run dir)}"
      launcher=(--nnodes="$nnodes" --rdzv-backend=c10d --rdzv-endpoint="$RDZV_ENDPOINT" --rdzv-id="$RUN_ID")
      where=torchrun/$RUN_ID
    else
      launcher=(--standalone)
      where=runs/$(date +%Y-%m-%d_%H-%M-%S)
    fi
    cmd=("$python" -m torch.distributed.run "${launcher[@]}" --nproc-per-node="$gpus" -m flashdrive_train "$job"
         "$(run_dir_override "$where")" "trainer.devices=$gpus" "trainer.num_nodes=$nnodes" "$@")
    ;;
  slurm)
    : "${SLURM_JOB_ID:?slurm mode runs inside an sbatch allocation}"
    # the same on every node and after every requeue; an array task has its own
    id=${SLURM_ARRAY_JOB_ID:+${SLURM_ARRAY_JOB_ID}_${SLURM_ARRAY_TASK_ID:-0}}
    id=${id:-$SLURM_JOB_ID}
    cmd=(srun --ntasks-per-node="$gpus" "$python" -m flashdrive_train "$job" "$(run_dir_override "slurm/$id")"
         "trainer.devices=$gpus" "trainer.num_nodes=${SLURM_NNODES:-1}" "$@")
    ;;
  *) echo "launch.sh: mode must be torchrun or slurm, got '$mode'" >&2; exit 2 ;;
esac
if [ -n "${DRY_RUN:-}" ]; then printf '%q ' "${cmd[@]}"; echo; exit 0; fi
exec "${cmd[@]}"
