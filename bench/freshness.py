"""Whether a benchmark result still describes the code: the commit it was measured at against selfcal_ros/ now.

A results JSON records its commit (`commit`, or compare.json's `meta.git`). It is current when git shows no change
to selfcal_ros/ between that commit and the working tree's HEAD, stale when there is one or when it records no
commit, and unknown when this clone does not have that commit (a shallow clone).
"""
from __future__ import annotations

import subprocess
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
CODE = "selfcal_ros"
MARK = "> measured at"          # the line report.py writes under each results section


def recorded_commit(doc: Any) -> str | None:
    """The commit a results document was measured at, or None."""
    if not isinstance(doc, dict):
        return None
    commit = doc.get("commit") or (doc.get("meta") or {}).get("git")
    return str(commit) if commit else None


def status(commit: str | None, repo: Path = REPO) -> tuple[str, int]:
    """("current" | "stale" | "unknown", files of selfcal_ros/ changed since `commit` (-1 when not known))."""
    if not commit:
        return "stale", -1
    known = subprocess.run(["git", "cat-file", "-e", f"{commit}^{{commit}}"], cwd=repo, capture_output=True)
    if known.returncode != 0:
        return "unknown", -1
    diff = subprocess.run(["git", "diff", "--name-only", commit, "HEAD", "--", CODE], cwd=repo,
                          capture_output=True, text=True)
    changed = len([line for line in diff.stdout.splitlines() if line.strip()])
    return ("current" if changed == 0 else "stale"), changed


def mark(source: str, doc: Any, repo: Path = REPO) -> str:
    """The freshness line of a results section: `> measured at <commit> (<source>): current | **stale** ...`."""
    commit = recorded_commit(doc)
    state, changed = status(commit, repo)
    short = commit[:7] if commit else "no recorded commit"
    text = {"current": "current (selfcal_ros/ unchanged since)",
            "stale": (f"**stale**: {changed} file(s) of selfcal_ros/ changed since" if changed >= 0
                      else "**stale**: no commit recorded, so not comparable with the code"),
            "unknown": "unknown here (this clone lacks that commit)"}[state]
    return f"{MARK} `{short}` (`{source}`): {text}"
