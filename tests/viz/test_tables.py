"""Markdown tables: cell formatting, bold best values, shape checks."""

from __future__ import annotations

import numpy as np
import pytest

from kltnet_jax.viz import format_cell, markdown_table


def _cells(line: str) -> list[str]:
    assert line.startswith("| ") and line.endswith(" |"), line
    return line[2:-2].split(" | ")


@pytest.mark.parametrize(
    ("value", "fmt", "text"),
    [
        (0.12345, "{:.3f}", "0.123"),
        (0.1234, "{:.1%}", "12.3%"),
        (np.float32(2.5), "{:.2f}", "2.50"),
        (np.int64(7), "{:d}", "7"),
        (3, None, "3"),
        (float("nan"), "{:.3f}", "n/a"),
        (None, "{:.3f}", "n/a"),
        (float("inf"), "{:.3f}", "inf"),
        (-np.inf, "{:.3f}", "-inf"),
        ("R6", "{:.3f}", "R6"),  # the format applies to numbers only
        (True, "{:.3f}", "True"),  # a bool is not a number here
        ("a | b", None, r"a \| b"),
    ],
)
def test_format_cell(value, fmt, text):
    assert format_cell(value, fmt) == text


def test_markdown_table_layout_and_formats():
    table = markdown_table(
        ["method", "< 1 px", "median [px]", "ms/frame"],
        [["KLTNet", 0.8123, 0.25, 12.34], ["KLT", 0.5, float("nan"), 1.0]],
        formats=[None, "{:.1%}", "{:.3f}", "{:.1f}"],
    )
    lines = table.split("\n")
    assert lines[1] == "|---|---|---|---|"
    assert [_cells(line) for line in (lines[0], *lines[2:])] == [
        ["method", "< 1 px", "median [px]", "ms/frame"],
        ["KLTNet", "81.2%", "0.250", "12.3"],
        ["KLT", "50.0%", "n/a", "1.0"],
    ]
    assert "**" not in table  # no best given: no bold


def test_markdown_table_bold_best():
    """min / max per column over finite numbers; ties all bold; non-finite cells never bold."""
    table = markdown_table(
        ["row", "error", "precision", "count"],
        [
            ["a", 0.5, 0.9, 10],
            ["b", 0.2, 0.9, 20],
            ["c", float("inf"), 0.1, 30],
            ["d", float("nan"), None, 40],
        ],
        formats=[None, "{:.2f}", "{:.1f}", "{:d}"],
        best=[None, "min", "max", None],
    )
    rows = [_cells(line) for line in table.split("\n")[2:]]
    assert rows == [
        ["a", "0.50", "**0.9**", "10"],
        ["b", "**0.20**", "**0.9**", "20"],
        ["c", "inf", "0.1", "30"],
        ["d", "n/a", "n/a", "40"],
    ]


def test_markdown_table_no_best_without_two_distinct_values():
    table = markdown_table(
        ["row", "same", "one", "none"],
        [["a", 1.0, 3.0, float("nan")], ["b", 1.0, float("inf"), "x"]],
        best=[None, "min", "max", "min"],
    )
    assert "**" not in table


def test_markdown_table_numpy_values_compare_with_python_ones():
    table = markdown_table(["v"], [[np.float64(0.25)], [np.float32(0.5)], [1]], formats=["{:.2f}"], best=["max"])
    assert [_cells(line) for line in table.split("\n")[2:]] == [["0.25"], ["0.50"], ["**1.00**"]]


def test_markdown_table_empty_rows():
    assert markdown_table(["a", "b"], []) == "| a | b |\n|---|---|"


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"rows": [[1, 2, 3]]}, "row 0 has 3 cells"),
        ({"rows": [[1, 2]], "formats": ["{:d}"]}, "2 columns, but 1 formats"),
        ({"rows": [[1, 2]], "best": ["min"]}, "2 columns, but 2 formats and 1 best"),
        ({"rows": [[1, 2]], "best": ["min", "lowest"]}, r"best\[1\]"),
    ],
)
def test_markdown_table_rejects_mismatched_shapes(kwargs, match):
    with pytest.raises(ValueError, match=match):
        markdown_table(["a", "b"], **kwargs)
