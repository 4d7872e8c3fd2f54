"""tests/mutation_report.py: scores per module from mutmut's results, and the table it writes."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
import mutation_report  # noqa: E402

RESULTS = """\
    services.db.priority.x_alerts_due__mutmut_1: killed
    services.db.priority.x_alerts_due__mutmut_2: survived
    services.db.priority.x_immobile__mutmut_1: timeout
    services.db.priority.x_immobile__mutmut_2: not checked
    services.common.outbox.xǁOutboxǁsend__mutmut_1: no tests
    services.common.outbox.xǁOutboxǁsend__mutmut_2: killed
not a result line
"""


def test_scores_count_timeouts_as_killed_and_leave_unrun_mutants_apart() -> None:
    got = mutation_report.parse(RESULTS)
    prio, outbox = got["services.db.priority"], got["services.common.outbox"]
    assert (prio["detected"], prio["missed"], prio["not_run"]) == (2, 1, 1)
    assert prio["score"] == pytest.approx(2 / 3)
    assert prio["survivors"] == ["services.db.priority.x_alerts_due__mutmut_2"]
    assert outbox["score"] == 0.5 and outbox["survivors"] == ["services.common.outbox.xǁOutboxǁsend__mutmut_1"]


def test_the_table_replaces_only_the_marked_section(tmp_path: Path) -> None:
    doc = tmp_path / "TESTING.md"
    doc.write_text(f"before\n{mutation_report.BEGIN}\nold\n{mutation_report.END}\nafter\n")
    mutation_report.write(mutation_report.parse(RESULTS), tmp_path / "m.json", doc)
    text = doc.read_text()
    assert text.startswith("before\n") and text.endswith("after\n") and "old" not in text
    assert "| `services.db.priority` | 3 (1 not run) | 2 | 1 | 66.7 % | 0 | 66.7 % |" in text


def test_a_subset_run_updates_only_the_modules_it_ran() -> None:
    previous = mutation_report.parse(RESULTS)
    fresh = mutation_report.parse("    services.db.priority.x_alerts_due__mutmut_1: killed\n"
                                  "    services.common.outbox.xǁOutboxǁsend__mutmut_1: not checked\n")
    merged = mutation_report.merge(fresh, previous)
    assert merged["services.db.priority"]["score"] == 1.0  # ran now: the fresh figure
    assert merged["services.common.outbox"] == previous["services.common.outbox"]  # not run now: kept


def test_equivalent_survivors_are_scored_apart_and_a_stale_entry_is_reported(tmp_path: Path) -> None:
    listed = tmp_path / "equivalent.txt"
    listed.write_text("# a comment line\n"
                      "services.db.priority.x_alerts_due__mutmut_2   # a reason\n"
                      "services.db.priority.x_immobile__mutmut_1\n")  # a timeout now: stale
    modules = mutation_report.parse(RESULTS)
    stale = mutation_report.annotate(modules, mutation_report.equivalents(listed))
    prio = modules["services.db.priority"]
    assert prio["equivalent"] == 1 and prio["score_without_equivalent"] == 1.0 and prio["score"] == pytest.approx(2 / 3)
    assert modules["services.common.outbox"]["score_without_equivalent"] == 0.5  # nothing listed there
    assert stale == ["services.db.priority.x_immobile__mutmut_1"]
    doc = tmp_path / "TESTING.md"
    doc.write_text(f"{mutation_report.BEGIN}\n{mutation_report.END}\n")
    mutation_report.write(modules, tmp_path / "m.json", doc)
    assert "| `services.db.priority` | 3 (1 not run) | 2 | 1 | 66.7 % | 1 | 100.0 % |" in doc.read_text()


def test_a_mutant_that_crashes_the_test_run_counts_as_killed() -> None:
    got = mutation_report.parse("    services.db.identify.x_match__mutmut_1: segfault\n"
                                "    services.db.identify.x_match__mutmut_2: survived\n")["services.db.identify"]
    assert (got["detected"], got["missed"], got["not_run"], got["score"]) == (1, 1, 0, 0.5)
