"""The one number format and markdown table every report uses."""

import math

from services.common.tables import fmt, md_table


def test_counts_stay_counts_and_missing_values_say_so():
    assert fmt(3) == "3" and fmt(12_345) == "12,345" and fmt(2500.0) == "2,500"
    assert fmt(2.25, 1) == "2.2" and fmt(0.5, 2) == "0.50" and fmt(7.0, 0) == "7"
    assert fmt(-1.5, 1, signed=True) == "-1.5" and fmt(2, signed=True) == "+2"
    assert fmt(None) == fmt(math.nan) == fmt(math.inf) == "-" and fmt(None, missing="n/a") == "n/a"
    assert fmt(12_345, thousands=False) == "12345" and fmt(True) == "True" and fmt("never") == "never"


def test_a_markdown_table_escapes_its_cells_and_right_aligns_numbers():
    lines = md_table(["policy", "coverage %"], [["a|b", 70.25], ["c\nd", None]])
    assert lines[1] == "| --- | ---: |"
    assert lines[2] == "| a\\|b | 70.2 |" and lines[3] == "| c d | - |"
    assert md_table(["x", "y"], [], right=[0])[1] == "| ---: | --- |"
