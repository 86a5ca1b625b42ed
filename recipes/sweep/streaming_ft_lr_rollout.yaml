# @package _global_
# streaming_ft over learning rate x rollout length range (a grid, Hydra's basic sweeper), then a
# summary table of full / streaming / fine-tuned minADE per job in <sweep dir>/summary.md.
#   python -m flashdrive_train streaming_ft sweep=streaming_ft_lr_rollout
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      streaming_ft.optimizer.lr: 1e-5,2e-5,1e-4
      streaming_ft.rollout: "[3,5],[5,9]"
