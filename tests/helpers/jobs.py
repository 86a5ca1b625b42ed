"""Composed job configs the tests share."""

from hydra import compose, initialize_config_dir

from flashdrive_train.paths import CONF_DIR


def compose_ft(tmp_path, *overrides):
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        return compose(
            "streaming_ft",
            overrides=[
                f"paths.root_dir={tmp_path}",
                f"paths.output_dir={tmp_path}/run",
                f"paths.cache_dir={tmp_path}/cache",
                "logger=csv",
                "data.num_clips=3",
                "+data.world.duration_s=10",
                "data.batch_size=2",
                "trainer.log_every_n_steps=1",
                "callbacks.model_checkpoint.every_n_train_steps=2",
                "streaming_ft.rollout=[3,4]",
                "streaming_ft.decode.max_new_tokens=4",
                "eval.steps=5",
                "eval.warmup=2",
                "eval.num_samples=2",
                "eval.max_new_tokens=4",
                "eval.max_clips=1",
                *overrides,
            ],
        )


def compose_drafter(tmp, base, out, *overrides):
    """A few-step drafter run (block 4) on the tiny base ``base``, its run dir ``tmp/out``."""
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        return compose(
            "drafter",
            overrides=[
                f"base={base}",
                f"paths.root_dir={tmp}",
                f"paths.output_dir={tmp}/{out}",
                f"paths.cache_dir={tmp}/cache",
                "logger=none",
                "data.num_clips=3",
                "+data.world.duration_s=10",
                "data.batch_size=2",
                "block=4",
                "trainer.max_steps=4",
                "trainer.val_check_interval=4",
                "callbacks.model_checkpoint.every_n_train_steps=2",
                "drafter.decode.max_new_tokens=6",
                "eval.max_windows=2",
                "eval.windows_per_clip=2",
                "eval.max_new_tokens=6",
                *overrides,
            ],
        )
