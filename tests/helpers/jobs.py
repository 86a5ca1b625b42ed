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
