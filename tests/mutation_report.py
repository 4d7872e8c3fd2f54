"""The mutation score per critical module, from mutmut's results: ``make mutation`` runs it last.

mutmut (configured in ``pyproject.toml``, ``[tool.mutmut]``) changes one thing at a time in the
critical modules (an operator, a constant, a condition, a returned value) and runs the unit tests
that cover the changed function; a mutant the tests do not notice *survived*. The score is
killed / (killed + survived + no tests): a timeout or a segfault counts as killed (the change made
the code hang or crash, which the test run noticed), and mutants never run (``not checked``, e.g. a
run cut short) are left out and counted apart, so a partial run reports what it measured and says
how much it left.

Survivors triaged as *equivalent* (no input can tell them from the code: ``docs/TESTING.md`` says
why, group by group) are listed by name in ``tests/mutation_equivalent.txt``; the table shows the
score both with them and without them, and a listed name that is no longer a survivor is reported
(the code changed under it, or a new test killed it) so that the list cannot go stale silently.

Writes ``docs/mutation.json`` (per module: counts per status and the score, and the surviving
mutants' names so that each can be shown with ``mutmut show NAME``) and rewrites the table between
the ``mutation`` markers in ``docs/TESTING.md``. Not a test: pytest collects only ``test_*.py``.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
from collections import Counter, defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BEGIN, END = "<!-- mutation:begin -->", "<!-- mutation:end -->"
DETECTED = ("killed", "timeout", "segfault")
MISSED = ("survived", "no tests")
LINE = re.compile(r"^\s*(?P<name>\S+): (?P<status>.+?)\s*$")
# a mutant is named <module>.x_<function>__mutmut_<n> or <module>.xǁ<Class>ǁ<method>__mutmut_<n>
MODULE = re.compile(r"^(?P<module>.+?)\.x[_ǁ]")
EQUIVALENT = ROOT / "tests" / "mutation_equivalent.txt"


def equivalents(path: Path = EQUIVALENT) -> set[str]:
    """The mutant names triaged as equivalent: the first word of each line; ``#`` starts a comment."""
    if not path.exists():
        return set()
    words = (line.split("#", 1)[0].split() for line in path.read_text().splitlines())
    return {w[0] for w in words if w}


def annotate(modules: dict[str, dict], equivalent: set[str]) -> list[str]:
    """Add each module's equivalent survivors and its score without them; return the listed names
    that are no longer survivors of a module that was run (stale entries)."""
    stale = []
    for module, m in modules.items():
        eq = [s for s in m["survivors"] if s in equivalent]
        real = m["detected"] + m["missed"] - len(eq)
        m["equivalent"] = len(eq)
        m["score_without_equivalent"] = m["detected"] / real if real else None
        if m["detected"] + m["missed"]:
            stale += sorted(n for n in equivalent - set(m["survivors"])
                            if (mod := MODULE.match(n)) and mod["module"] == module)
    return stale


def parse(results: str) -> dict[str, dict]:
    """Per module: status counts, the score and the surviving mutants, from ``mutmut results --all``."""
    counts: dict[str, Counter] = defaultdict(Counter)
    survivors: dict[str, list[str]] = defaultdict(list)
    for line in results.splitlines():
        m = LINE.match(line)
        if not m or not (mod := MODULE.match(m["name"])):
            continue
        module, status = mod["module"], m["status"]
        counts[module][status] += 1
        if status in MISSED:
            survivors[module].append(m["name"])
    out = {}
    for module in sorted(counts):
        c = counts[module]
        detected, missed = sum(c[s] for s in DETECTED), sum(c[s] for s in MISSED)
        out[module] = {"counts": dict(c), "detected": detected, "missed": missed,
                       "not_run": sum(c.values()) - detected - missed,
                       "score": detected / (detected + missed) if detected + missed else None,
                       "survivors": survivors[module]}
    return out


def merge(fresh: dict[str, dict], previous: dict[str, dict]) -> dict[str, dict]:
    """The fresh results, except that a module with no mutant run this time keeps its previous
    measured entry (a subset run, ``make mutation MUTANTS=...``, updates only what it ran; mutmut's
    own results live in ``mutants/``, which a new checkout does not have)."""
    out = dict(previous)
    for module, m in fresh.items():
        if m["detected"] + m["missed"] or module not in previous:
            out[module] = m
    return dict(sorted(out.items()))


def table(modules: dict[str, dict]) -> str:
    rows = ["| module | mutants run | killed | survived | score | of the survivors, equivalent (triaged) | "
            "score without them |", "|---|---|---|---|---|---|---|"]
    pct = lambda x: "n/a" if x is None else f"{100 * x:.1f} %"  # noqa: E731
    for module, m in modules.items():
        run = m["detected"] + m["missed"]
        left = f" ({m['not_run']} not run)" if m["not_run"] else ""
        rows.append(f"| `{module}` | {run}{left} | {m['detected']} | {m['missed']} | {pct(m['score'])} | "
                    f"{m.get('equivalent', 0)} | {pct(m.get('score_without_equivalent', m['score']))} |")
    return "\n".join(rows)


def write(modules: dict[str, dict], json_path: Path, doc: Path) -> None:
    json_path.write_text(json.dumps(modules, indent=1) + "\n")
    text = doc.read_text()
    if BEGIN not in text or END not in text:
        raise SystemExit(f"{doc}: no {BEGIN} ... {END} section to fill")
    head, rest = text.split(BEGIN, 1)
    doc.write_text(f"{head}{BEGIN}\n{table(modules)}\n{END}{rest.split(END, 1)[1]}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", type=Path, help="a saved `mutmut results --all true` (default: run it)")
    ap.add_argument("--json", type=Path, default=ROOT / "docs" / "mutation.json")
    ap.add_argument("--doc", type=Path, default=ROOT / "docs" / "TESTING.md")
    args = ap.parse_args(argv)
    if args.results:
        text = args.results.read_text()
    else:
        mutmut = Path(sys.executable).with_name("mutmut")
        text = subprocess.run([str(mutmut), "results", "--all", "true"], cwd=ROOT, check=True,
                              capture_output=True, text=True).stdout
    modules = parse(text)
    if not modules:
        print("mutation_report: no mutant results (run `mutmut run` first)", file=sys.stderr)
        return 2
    if args.json.exists():
        modules = merge(modules, json.loads(args.json.read_text()))
    for name in annotate(modules, equivalents()):
        print(f"mutation_report: {name} is listed as equivalent but is no longer a survivor", file=sys.stderr)
    write(modules, args.json, args.doc)
    print(table(modules))
    return 0


if __name__ == "__main__":
    sys.exit(main())
