"""report.py: the one writer of the jobs' tables (console + markdown), JSON and figures."""

import json

import pytest

from flashdrive_train.report import Table, save_figure, subplots, value_at, write_json, write_markdown


def test_table_markdown_aligns_labels_left_and_figures_right():
    t = Table("t", ["row", "a", "b"])
    t.add_row("x", "1.00", "2.00")
    t.add_row("y", "3.00", "-")
    assert t.markdown() == "| row | a | b |\n|---|---:|---:|\n| x | 1.00 | 2.00 |\n| y | 3.00 | - |"
    assert Table("t", ["a", "b"], left=2).markdown() == "| a | b |\n|---|---|"
    assert [c.justify for c in t.rich().columns] == ["left", "right", "right"]


def test_a_row_of_the_wrong_width_is_refused():
    with pytest.raises(ValueError, match=r"table 't': 1 cells for 2 columns"):
        Table("t", ["a", "b"]).add_row("x")


def test_markdown_blocks_are_separated_by_blank_lines_and_json_is_indented(tmp_path):
    write_markdown(tmp_path / "r.md", "title", "| a |", "note")
    assert (tmp_path / "r.md").read_text() == "title\n\n| a |\n\nnote\n"
    write_json(tmp_path / "r.json", {"x": [1, 2], "p": tmp_path})  # a Path is written as its text
    assert (tmp_path / "r.json").read_text() == json.dumps({"x": [1, 2], "p": str(tmp_path)}, indent=2)


def test_save_figure_writes_a_png(tmp_path):
    fig, ax = subplots(figsize=(2, 2))
    ax.plot([0, 1], [1, 0])
    save_figure(fig, tmp_path / "f.png")
    assert (tmp_path / "f.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_value_at_follows_a_dotted_path_and_gives_none_where_it_breaks():
    result = {"rows": {"all": {"speedup": {"total": 2.5}}}, "tau": 3.0}
    assert value_at(result, "rows.all.speedup.total") == 2.5
    assert value_at(result, "tau") == 3.0
    assert value_at(result, "rows.none.speedup") is None
    assert value_at(result, "tau.x") is None  # through a number
