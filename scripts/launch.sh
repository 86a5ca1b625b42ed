#!/usr/bin/env bash
# Launch a job on several GPUs or nodes with one run dir shared by every rank (Hydra's default run dir
# is a timestamp, which ranks started a second apart would not agree on). Lightning's DDP picks the
# ranks up from torchrun's or SLURM's environment; rank 0 alone writes the config and the export.
#
#   scripts/launch.sh torchrun GPUS JOB [overrides]    one node, GPUS processes (torchrun --standalone)
#   sbatch --nodes=N --ntasks-per-node=GPUS --gpus-per-node=GPUS scripts/launch.sh slurm GPUS JOB [overrides]
#
# e.g. scripts/launch.sh torchrun 8 streaming_ft experiment=streaming_ft/alpamayo1_5 base=/ckpt/A15 data.root=/data/pav
# RUN_DIR=... overrides the run dir; DRY_RUN=1 prints the command instead of running it;
# PYTHON=... the interpreter (default: .venv/bin/python if present, else python).
set -euo pipefail
mode=${1:?usage: launch.sh torchrun|slurm GPUS JOB [overrides]}
gpus=${2:?number of processes (GPUs) per node}
job=${3:?job name}
shift 3
python=${PYTHON:-$([ -x .venv/bin/python ] && echo .venv/bin/python || echo python)}
case "$mode" in
  torchrun)
    run_dir=${RUN_DIR:-logs/$job/runs/$(date +%Y-%m-%d_%H-%M-%S)}
    cmd=("$python" -m torch.distributed.run --standalone --nproc_per_node="$gpus" -m flashdrive_train "$job"
         "hydra.run.dir=$run_dir" "trainer.devices=$gpus" trainer.num_nodes=1 trainer.strategy=ddp "$@")
    ;;
  slurm)
    : "${SLURM_JOB_ID:?slurm mode runs inside an sbatch allocation}"
    run_dir=${RUN_DIR:-logs/$job/runs/slurm-$SLURM_JOB_ID}  # the same on every node
    cmd=(srun "$python" -m flashdrive_train "$job" "hydra.run.dir=$run_dir" "trainer.devices=$gpus"
         "trainer.num_nodes=${SLURM_NNODES:-1}" trainer.strategy=ddp "$@")
    ;;
  *) echo "launch.sh: mode must be torchrun or slurm, got '$mode'" >&2; exit 2 ;;
esac
if [ -n "${DRY_RUN:-}" ]; then printf '%q ' "${cmd[@]}"; echo; exit 0; fi
exec "${cmd[@]}"
