"""The docs as a manual: the results index names every results folder, relative links resolve,
and the manual (README, docs/ outside docs/log/, the package sources) holds no narrative of the
project's own work periods."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "experiments" / "results"

# "the fifteenth session", "this VM", "the seventeenth work period": history belongs to git and
# to docs/log/, not to the manual.
NARRATIVE = re.compile(
    r"\b(first|second|third|fourth|fifth|sixth|seventh|eighth|ninth|tenth|eleventh|twelfth|"
    r"thirteenth|fourteenth|fifteenth|sixteenth|seventeenth|eighteenth|nineteenth|twentieth)"
    r" (session|work period)s?(?![\w-])|\bthis VM\b|\bthe (dev |shared )?VM\b|closing notes?\b",
    re.IGNORECASE,
)


def _manual_files() -> list[Path]:
    docs = [p for p in (ROOT / "docs").rglob("*.md") if "log" not in p.relative_to(ROOT / "docs").parts[:-1]]
    code = [
        *(ROOT / "kltnet_jax").rglob("*.py"),
        *(ROOT / "kltnet_jax").rglob("*.md"),
        *(ROOT / "data_gen").rglob("*.py"),
    ]
    return [ROOT / "README.md", *docs, *code]


def test_the_results_index_names_every_folder():
    index = (RESULTS / "README.md").read_text()
    folders = sorted(p.name for p in RESULTS.iterdir() if p.is_dir())
    assert folders, "no results folders"
    missing = [f for f in folders if f"`{f}/`" not in index]
    assert not missing, f"experiments/results/README.md does not index {missing}"


def test_the_manual_holds_no_work_period_narrative():
    hits = []
    for path in _manual_files():
        for n, line in enumerate(path.read_text().splitlines(), 1):
            if NARRATIVE.search(line):
                hits.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()}")
    assert not hits, "\n".join(hits)


def test_the_narrative_check_sees_what_it_must():
    assert NARRATIVE.search("measured in the sixteenth session")
    assert NARRATIVE.search("on this VM, nothing else running")
    assert not NARRATIVE.search("the first session-local compilation cache")


def test_relative_links_in_the_docs_resolve():
    link = re.compile(r"\]\(([^)#\s]+)(#[^)]*)?\)")
    bad = []
    for path in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), RESULTS / "README.md"]:
        for target, _ in link.findall(path.read_text()):
            if "://" in target:
                continue
            if not (path.parent / target).exists():
                bad.append(f"{path.relative_to(ROOT)} -> {target}")
    assert not bad, bad
