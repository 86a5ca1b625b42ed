# @package _global_
# Optional: Optuna's TPE over the streaming_ft learning rate and warm-up, minimising the fine-tuned
# expert's streaming minADE_1. Needs the extra: pip install -e ".[sweep]" (hydra-optuna-sweeper).
#   python -m flashdrive_train streaming_ft sweep=streaming_ft_optuna
defaults:
  - override /hydra/sweeper: optuna

optimized_metric: streaming_ft.minade_1  # what run() returns to the sweeper (a dotted path into result.json)
hydra:
  mode: MULTIRUN
  sweeper:
    direction: minimize
    sampler:
      seed: 0  # the same trials on a rerun
    n_trials: 8
    n_jobs: 1
    params:
      streaming_ft.optimizer.lr: tag(log, interval(1e-5, 1e-3))
      streaming_ft.warmup: range(0, 40, step=10)
