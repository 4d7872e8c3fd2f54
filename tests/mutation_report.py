"""The mutation score per critical module, from mutmut's results: ``make mutation`` runs it last.

mutmut (configured in ``pyproject.toml``, ``[tool.mutmut]``) changes one thing at a time in the
critical modules (an operator, a constant, a condition, a returned value) and runs the unit tests
that cover the changed function; a mutant the tests do not notice *survived*. The score is
killed / (killed + survived + no tests): a timeout counts as killed (the change made the code
hang, which a test noticed), and mutants never run (``not checked``, e.g. a run cut short) are left
out and counted apart, so a partial run reports what it measured and says how much it left.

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
DETECTED = ("killed", "timeout")
MISSED = ("survived", "no tests")
LINE = re.compile(r"^\s*(?P<name>\S+): (?P<status>.+?)\s*$")
# a mutant is named <module>.x_<function>__mutmut_<n> or <module>.xǁ<Class>ǁ<method>__mutmut_<n>
MODULE = re.compile(r"^(?P<module>.+?)\.x[_ǁ]")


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
    rows = ["| module | mutants run | killed | survived | score |", "|---|---|---|---|---|"]
    for module, m in modules.items():
        run = m["detected"] + m["missed"]
        score = "n/a" if m["score"] is None else f"{100 * m['score']:.1f} %"
        left = f" ({m['not_run']} not run)" if m["not_run"] else ""
        rows.append(f"| `{module}` | {run}{left} | {m['detected']} | {m['missed']} | {score} |")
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
    write(modules, args.json, args.doc)
    print(table(modules))
    return 0


if __name__ == "__main__":
    sys.exit(main())
