import os

# before anything imports huggingface_hub or wandb
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("WANDB_MODE", "disabled")
# before torch: the tiny models gain nothing from intra-op threads, and the jobs the tests start (CLI
# runs, prepare and DataLoader workers) inherit it, so threads do not oversubscribe a small machine
os.environ.setdefault("OMP_NUM_THREADS", "1")

import signal  # noqa: E402

import pytest  # noqa: E402
import torch
from helpers.jobs import EVAL_SETS_ENV, compose_ft

from flashdrive_train.data.world.tokenizer import build_tiny_tokenizer
from flashdrive_train.jobs.common import vla_config
from flashdrive_train.jobs.rundir import PREEMPT_SIGNALS
from flashdrive_train.jobs.training import ensure_prepared
from flashdrive_train.model import save_vla
from flashdrive_train.model.vla import AlpamayoVLA


@pytest.fixture(autouse=True)
def _signals():
    """Jobs run in-process install their preemption handlers: put pytest's back after each test."""
    before = {s: signal.getsignal(s) for s in PREEMPT_SIGNALS}
    yield
    for s, h in before.items():
        signal.signal(s, h)


@pytest.fixture(autouse=True)
def _deterministic():
    torch.manual_seed(0)
    dtype = torch.get_default_dtype()
    yield
    torch.set_default_dtype(dtype)


@pytest.fixture(scope="session", autouse=True)
def _shared_eval_sets(tmp_path_factory):
    """One folder of prepared evaluation sets for the session (``helpers.jobs.EVAL_SETS_ENV``): the
    small runs' eval set (``eval_data.num_clips=2``) is prepared once, not once per test's cache, as
    every job with the same settings reuses it outside the tests."""
    os.environ[EVAL_SETS_ENV] = str(tmp_path_factory.mktemp("eval_sets"))
    yield
    os.environ.pop(EVAL_SETS_ENV, None)


@pytest.fixture(scope="module")
def ft_setup(tmp_path_factory):
    """Prepared clips and an (untrained) tiny base checkpoint with its tokenizer."""
    tmp = tmp_path_factory.mktemp("streaming_ft")
    cfg = compose_ft(tmp)
    model_cfg = vla_config(cfg)
    path, _ = ensure_prepared(cfg, model_cfg)
    torch.manual_seed(0)
    base = tmp / "base"
    save_vla(AlpamayoVLA(model_cfg), base)
    build_tiny_tokenizer(model_cfg).save(str(base / "tokenizer.json"))
    return tmp, path, base
