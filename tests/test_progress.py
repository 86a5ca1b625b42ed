"""flashdrive_train/progress.py: the long loops' progress, a rich bar in a terminal, bounded plain log
lines elsewhere, nothing on ranks other than 0; and the loops that use it (an evaluation, the eval
job's rows, checkpoint shards) show theirs."""

import logging
import re
from io import StringIO

import lightning as L
import pytest
import torch
from helpers.models import builder_for, clip_windows, make_model
from lightning.pytorch.callbacks import ProgressBar
from lightning.pytorch.utilities import rank_zero_only
from rich.console import Console

from flashdrive_train import progress
from flashdrive_train.progress import PlainLines, counting, track

PLAIN = Console(file=StringIO())  # not a terminal: plain lines
LOGGER = "flashdrive_train.progress"


def lines(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name == LOGGER]


def test_a_wrapped_loop_yields_exactly_its_items_in_either_mode(caplog):
    """contract: track yields the iterable's items, in order, each once, plain or rich."""
    items = [object() for _ in range(7)]
    tty = Console(force_terminal=True, file=StringIO())
    with caplog.at_level(logging.INFO, LOGGER):
        assert list(track(items, "plain", console=PLAIN)) == items
        assert list(track(iter(items), "no length", console=PLAIN)) == items
        assert list(track(items, "rich", console=tty)) == items


def test_plain_mode_writes_a_bounded_number_of_lines_with_counts(caplog):
    """contract: not in a terminal, 1000 items give a start line, one per tenth and no more (no carriage
    returns), each with done/total, the percentage and the elapsed time, ETA until the end."""
    with caplog.at_level(logging.INFO, LOGGER):
        for _ in track(range(1000), "scoring", unit="windows", console=PLAIN):
            pass
    out = lines(caplog)
    assert len(out) == 11, out
    assert out[0].startswith("scoring: 0/1000 windows (0%)")
    assert re.fullmatch(r"scoring: 300/1000 windows \(30%\), \d+\.\ds elapsed, ETA \d+\.\ds", out[3])
    assert out[-1].startswith("scoring: 1000/1000 windows (100%)") and "ETA" not in out[-1]
    assert not any("\r" in line for line in out)


def test_plain_mode_threshold_is_a_setting_and_slow_items_get_a_heartbeat(caplog, monkeypatch):
    """contract: PlainLines sets the rate: every_fraction=0.5 gives start, half, end; an item slower
    than every_seconds gets its line (here each item takes 100 s on a fake clock), an unknown length
    ends with a done line; a bad setting is refused."""
    with caplog.at_level(logging.INFO, LOGGER):
        list(track(range(10), "halves", console=PLAIN, plain=PlainLines(every_fraction=0.5)))
        assert len(lines(caplog)) == 3
        caplog.clear()
        clock = iter(range(0, 10_000, 100))
        monkeypatch.setattr(progress, "_now", lambda: next(clock))
        list(track(iter(range(4)), "slow", console=PLAIN, plain=PlainLines(every_seconds=150)))
    assert lines(caplog) == [
        "slow: 0 items, 0.0s elapsed",
        "slow: 2 items, 0:03:20 elapsed",
        "slow: 4 items, 0:06:40 elapsed",
        "slow: 4 items, 0:08:20 elapsed (done)",
    ]
    with pytest.raises(ValueError, match="every_fraction"):
        PlainLines(every_fraction=0)


def test_counting_advances_by_many_and_a_short_loop_says_where_it_ended(caplog):
    """contract: counting's advance(n) (prepare's reused parts) passes several tenths in one line;
    a loop that ends short of its total ends with a done line; disabled or empty, nothing."""
    with caplog.at_level(logging.INFO, LOGGER):
        with counting("prepare clips", 100, unit="clips", console=PLAIN) as advance:
            advance(50)
            advance(20)
        with counting("off", 10, console=PLAIN, enabled=False) as advance:
            advance(3)
        list(track([], "empty", console=PLAIN))
    out = [line.split(",")[0] for line in lines(caplog)]
    assert out == [
        "prepare clips: 0/100 clips (0%)",
        "prepare clips: 50/100 clips (50%)",
        "prepare clips: 70/100 clips (70%)",
        "prepare clips: 70 of 100 clips",
    ]
    assert lines(caplog)[-1].endswith("(done)")


def test_terminal_mode_renders_a_rich_bar_and_nested_loops_share_it(caplog):
    """contract: in a terminal, a rich bar with description and done/total; a loop inside a tracked one
    adds its own bar to the same display; no plain lines."""
    file = StringIO()
    tty = Console(force_terminal=True, width=120, file=file)
    seen = []
    with caplog.at_level(logging.INFO, LOGGER):
        for _ in track(range(3), "rows", console=tty):
            for _ in track(range(5), "clips", console=tty):
                seen.append([(t.description, t.completed, t.total) for t in progress._display.tasks])
            seen.append([t.description for t in progress._display.tasks])
    assert seen[7] == [("rows", 1, 3), ("clips", 1, 5)]  # the second row's second clip
    assert seen[5] == seen[11] == ["rows"]  # each row's clips bar dropped when they are done
    text = file.getvalue()
    assert "rows" in text and "3/3" in text and "100%" in text and "ETA" in text
    assert "━" in text  # the bar
    assert lines(caplog) == []
    assert progress._display is None  # the display ended with its outermost loop


def test_other_ranks_are_silent(caplog, monkeypatch):
    """contract: under DDP a rank other than 0 yields the items and shows nothing, either mode."""
    monkeypatch.setattr(rank_zero_only, "rank", 1)
    file = StringIO()
    with caplog.at_level(logging.INFO, LOGGER):
        assert list(track(range(4), "plain", console=PLAIN)) == [0, 1, 2, 3]
        assert list(track(range(4), "rich", console=Console(force_terminal=True, file=file))) == [0, 1, 2, 3]
    assert lines(caplog) == [] and file.getvalue() == ""


def test_the_rank_comes_from_the_launcher_before_lightning_is_imported(monkeypatch):
    """contract: loading a checkpoint need not import Lightning: without it, RANK (torchrun, Lightning's
    launcher) or SLURM_PROCID decide; with it, Lightning's rank."""
    import sys

    assert progress._rank() == 0
    monkeypatch.setattr(rank_zero_only, "rank", 3)
    assert progress._rank() == 3
    monkeypatch.delitem(sys.modules, "lightning.fabric.utilities.rank_zero")
    for key in ("RANK", "LOCAL_RANK", "SLURM_PROCID", "JSM_NAMESPACE_RANK"):
        monkeypatch.delenv(key, raising=False)
    assert progress._rank() == 0
    monkeypatch.setenv("SLURM_PROCID", "2")
    assert progress._rank() == 2


def test_sft_evaluation_emits_its_progress_lines(caplog):
    """contract: sft's held-out evaluation reports its batches (plain lines under pytest's capture)."""
    from flashdrive_train.jobs.sft import evaluate
    from flashdrive_train.schema import default_section
    from flashdrive_train.schema.sections import SftEvalSchema

    model = make_model(layers=1)
    eval_cfg = default_section(
        "sft", "eval", SftEvalSchema, batch_size=1, num_samples=1, num_steps=1, max_new_tokens=2
    )
    with caplog.at_level(logging.INFO, LOGGER):
        evaluate(model, builder_for(model), clip_windows(model, 2), eval_cfg, seed=0)
    out = lines(caplog)
    assert out[0].startswith("sft: held-out evaluation: 0/2 batches")
    assert out[-1].startswith("sft: held-out evaluation: 2/2 batches (100%)")


def test_eval_rows_and_shard_loading_show_their_counts(caplog, tmp_path):
    """contract: score_row counts the compile warm-up and the scored steps; loading a sharded
    checkpoint counts its shards."""
    from helpers.scoring import CLIPS, Engine

    from flashdrive_train.inference.scoring import score_row
    from flashdrive_train.model.loading import load_into_meta, stored_tensors, write_safetensors_dir

    state = {f"w{i}": torch.full((4,), float(i)) for i in range(3)}
    write_safetensors_dir(state, tmp_path, max_shard_bytes=16)  # one tensor per shard
    module = torch.nn.ParameterDict({k: torch.nn.Parameter(torch.empty(4, device="meta")) for k in state})
    with caplog.at_level(logging.INFO, LOGGER):
        score_row(Engine(), CLIPS, torch.zeros(2, 3, 2, 64, 2), warmup=1, warmup_clips=1)
        load_into_meta(module, stored_tensors(tmp_path), dtype_for=lambda _: torch.float32)
    out = lines(caplog)
    assert any(line.startswith("compile warm-up: 3/3 steps (100%)") for line in out), out
    assert any(line.startswith("scoring: 6/6 steps (100%)") for line in out), out
    assert any(re.match(rf"loading {re.escape(str(tmp_path))}: 3/3 shards \(100%\)", line) for line in out)
    assert torch.equal(module["w2"], state["w2"])


def test_log_lines_written_during_a_bar_print_through_the_display(monkeypatch):
    """contract: while a bar is live, a root StreamHandler on stdout writes through the display (above
    the bar, not into it) and gets its own stream back afterwards."""
    import sys

    file, own = StringIO(), StringIO()
    monkeypatch.setattr(sys, "stdout", own)
    handler = logging.StreamHandler(sys.stdout)
    root = logging.getLogger()
    root.addHandler(handler)
    try:
        for _ in track(range(2), "rows", console=Console(force_terminal=True, file=file)):
            logging.getLogger("flashdrive_train.jobs.eval").warning("a row's log line")
    finally:
        root.removeHandler(handler)
    assert handler.stream is own and own.getvalue() == ""
    assert file.getvalue().count("a row's log line") == 2


class _Steps(L.LightningModule):
    """The least a Trainer can fit: one weight, a constant batch."""

    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(1))

    def training_step(self, batch, batch_idx):
        return (self.w - batch).pow(2).mean()

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.1)

    def train_dataloader(self):
        return torch.utils.data.DataLoader(torch.ones(100, 1), batch_size=1)


def test_training_in_a_log_file_shows_plain_step_lines(caplog, tmp_path):
    """contract: not in a terminal, build_trainer replaces the progress bar (which would draw nothing
    until the end) by plain lines of training steps at PLAIN_LINES' rate: 20 steps give a start line
    and one per tenth."""
    from helpers.jobs import compose_job

    from flashdrive_train.jobs.callbacks import PlainTrainingProgress
    from flashdrive_train.jobs.training import build_trainer

    cfg = compose_job("sft", tmp_path, "logger=none", "trainer.max_steps=20")
    trainer = build_trainer(cfg)  # pytest captures stdout: the console is no terminal
    assert not any(isinstance(c, ProgressBar) for c in trainer.callbacks)
    assert any(isinstance(c, PlainTrainingProgress) for c in trainer.callbacks)
    with caplog.at_level(logging.INFO, LOGGER):
        L.Trainer(
            max_steps=20,
            callbacks=[PlainTrainingProgress()],
            enable_progress_bar=False,
            logger=False,
            enable_checkpointing=False,
            enable_model_summary=False,
            default_root_dir=tmp_path,
        ).fit(_Steps())
    out = lines(caplog)
    assert len(out) == 11, out
    assert out[0].startswith("train: 0/20 steps (0%)") and out[-1].startswith("train: 20/20 steps (100%)")
