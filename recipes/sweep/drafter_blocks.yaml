# @package _global_
# The drafter at both of the paper's block sizes, one run dir (and wandb run) each, then a summary
# table of τ per block in <sweep dir>/summary.md. The same as `-m block=8,16`.
#   python -m flashdrive_train drafter sweep=drafter_blocks
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      block: 8,16
