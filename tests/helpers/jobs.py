"""Job configs the tests compose: a small run (3 short clips, batch 2, CSV logs; an eval set of 2
clips) in a temporary root."""

import os

from hydra import compose, initialize_config_dir
from omegaconf import DictConfig

from flashdrive_train.compose import register_structured_configs
from flashdrive_train.paths import CONF_DIR

SMALL_RUN = [
    "logger=csv",
    "data.num_clips=3",
    "++eval_data.num_clips=2",  # ++: eval_data=held_out (data=physical_ai_av) has no such key
    "data.world.duration_s=10",
    "data.batch_size=2",
    "trainer.log_every_n_steps=1",
    "callbacks.checkpoint.every_n_train_steps=2",
]

# every test composes through Hydra (here, or with initialize_config_dir itself); conftest imports this
register_structured_configs()


# a folder for prepared eval sets shared by the session's tests (conftest sets it): keyed by their
# settings like every prepared folder, so one is prepared once; unset, each test's cache holds its own
EVAL_SETS_ENV = "FLASHDRIVE_TEST_EVAL_SETS"


def shared_eval_sets() -> list[str]:
    root = os.environ.get(EVAL_SETS_ENV)
    return [f"++eval_data.prepared_root={root}"] if root else []


def compose_job(job: str, tmp_path, *overrides: str) -> DictConfig:
    """``job``'s config for a small run whose root, output and cache lie under ``tmp_path`` (the eval
    set's folder in the session's shared one, ``shared_eval_sets``)."""
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        dirs = [
            f"paths.root_dir={tmp_path}",
            f"paths.output_dir={tmp_path}/run",
            f"paths.cache_dir={tmp_path}/cache",
            *shared_eval_sets(),
        ]
        return compose(job, overrides=[*dirs, *SMALL_RUN, *overrides])


def compose_ft(tmp_path, *overrides: str) -> DictConfig:
    """A small streaming_ft run: rollouts of 3-4 windows, 4 CoC tokens, one held-out clip scored."""
    return compose_job(
        "streaming_ft",
        tmp_path,
        "streaming_ft.rollout=[3,4]",
        "streaming_ft.decode.max_new_tokens=4",
        "eval.steps=5",
        "eval.warmup=2",
        "eval.num_samples=2",
        "eval.max_new_tokens=4",
        "eval.max_clips=1",
        *overrides,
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
                *shared_eval_sets(),
                "logger=none",
                "data.num_clips=3",
                "++eval_data.num_clips=2",  # ++: eval_data=held_out (data=physical_ai_av) has no such key
                "data.world.duration_s=10",
                "data.batch_size=2",
                "block=4",
                "trainer.max_steps=4",
                "trainer.val_check_interval=4",
                "callbacks.checkpoint.every_n_train_steps=2",
                "drafter.decode.max_new_tokens=6",
                "eval.max_windows=2",
                "eval.windows_per_clip=2",
                "eval.max_new_tokens=6",
                *overrides,
            ],
        )


class FakeTrainer:
    """What ``jobs.runner.fit_evaluate_export`` uses of a Lightning trainer: a fit that trains three
    steps (or raises ``fail``), callbacks, loggers, rank flags and ``save_checkpoint`` writing a marker
    file."""

    def __init__(self, rank: int = 0, fail: BaseException | None = None):
        self.global_rank, self.is_global_zero, self.global_step, self.fail = rank, rank == 0, 0, fail
        self.fit_args, self.callbacks = None, []
        self.loggers = []  # what the report is logged into (jobs.logs.log_report)

    def fit(self, module, **kwargs):
        self.fit_args = (module, kwargs)
        if self.fail is not None:
            raise self.fail
        self.global_step = 3

    def save_checkpoint(self, path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(f"step {self.global_step}")
