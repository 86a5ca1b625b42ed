"""Every closed list of choices a config may name, in one place that imports nothing.

``schema`` checks a config against these lists before any work starts, and the code that acts on the
choice (the engine, quantisation, the drafter job, describe) reads the same tuple, so a new choice is
added once. The module stays free of torch and Lightning: the CLI's check path imports it.
"""

from __future__ import annotations

# weight quantisation of the transformer blocks (inference.quant)
QUANT_MODES = ("none", "int8", "w4a8", "w4a8_reference", "w4a8_fp8", "w4a8_fp8_reference")

# the engine switches a row of eval may set (inference.engine.Switches)
ROW_SWITCHES = ("streaming", "speculative", "adaptive_steps", "fused", "compile", "quant", "guidance")

# the prefill a drafter's contexts are captured under (jobs.drafter)
DRAFTER_CONTEXTS = ("full", "streaming")

# Alpamayo's nine special tokens that no prompt uses (Alpamayo 1.5 renames them _padding_0.._padding_8,
# model.tokens); a drafter's MASK may be any of them (model.drafter), R1's names
DRAFTER_MASK_TOKENS = (
    "image_pre_tkn",
    "traj_history_pre_tkn",
    "meta_action_start",
    "meta_action_end",
    "traj_future_pre_tkn",
    "vectorized_wm",
    "vectorized_wm_start",
    "vectorized_wm_end",
    "vectorized_wm_pre_tkn",
)

# where eval_data's held-out windows come from (data.evalset)
EVAL_DATA_SYNTHETIC, EVAL_DATA_HELD_OUT = "synthetic", "held_out"
EVAL_DATA_SOURCES = (EVAL_DATA_SYNTHETIC, EVAL_DATA_HELD_OUT)

# the jobs whose per-GPU memory describe estimates (jobs.describe)
ESTIMATED_JOBS = ("streaming_ft", "drafter")

# Lightning's accepted ``precision`` values (``lightning.fabric.connector._PRECISION_INPUT``) and ours:
# "auto" (jobs.training.resolve_precision)
PRECISIONS = (
    "auto",
    *(64, 32, 16, "64", "32", "16", "bf16"),
    *("transformer-engine", "transformer-engine-float16", "16-true", "16-mixed", "bf16-true"),
    *("bf16-mixed", "32-true", "64-true"),
)

# the keyword arguments a config may give ``lightning.Trainer``, in its signature's order: all of them
# but the four ``jobs.training.build_trainer`` passes itself (logger, callbacks, default_root_dir,
# plugins). Written here, not read from Lightning, because importing Lightning costs the CLI seconds;
# a test compares it with the installed Lightning's signature.
TRAINER_PASSED = ("logger", "callbacks", "default_root_dir", "plugins")
TRAINER_KEYWORDS = (
    *("accelerator", "strategy", "devices", "num_nodes", "precision", "fast_dev_run"),
    *("max_epochs", "min_epochs", "max_steps", "min_steps", "max_time"),
    *("limit_train_batches", "limit_val_batches", "limit_test_batches", "limit_predict_batches"),
    *("overfit_batches", "val_check_interval", "check_val_every_n_epoch", "num_sanity_val_steps"),
    *("log_every_n_steps", "enable_checkpointing", "enable_progress_bar", "enable_model_summary"),
    *("accumulate_grad_batches", "gradient_clip_val", "gradient_clip_algorithm", "deterministic"),
    *("benchmark", "inference_mode", "use_distributed_sampler", "profiler", "detect_anomaly"),
    *("barebones", "sync_batchnorm", "reload_dataloaders_every_n_epochs", "enable_autolog_hparams"),
    "model_registry",
)
