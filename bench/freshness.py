"""Whether a benchmark result still describes the code: the commit it was measured at against the code it runs now.

A results JSON records its commit (`commit`, or compare.json's `meta.git`) and its command. The code a result
depends on is the set of selfcal_ros/ files its bench script runs (`depends_on`: the static import closure, with the
processes it starts), or the whole of selfcal_ros/ when that cannot be told (no bench script in the command, or the
test suite's record), documents (*.md) aside. A result is current when git shows no change to those files between
its commit and HEAD, stale when there is one or when it records no commit, and unknown when this clone lacks that
commit (shallow).
"""
from __future__ import annotations

import ast
import re
import subprocess
from functools import lru_cache
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
CODE = "selfcal_ros"
MARK = "> measured at"          # the line report.py writes under each results section
# The processes a bench starts, by the name it starts them with (setup.py's console_scripts, `-m` modules).
ENTRY_POINTS = {"recalibrator": "selfcal_ros/node.py", "selfcal": "selfcal_ros/cli.py",
                "selfcal_ros.cli": "selfcal_ros/cli.py"}
START = r"""(/\s*|["']-m["'],\s*)["']{}["']"""   # `BIN / "name"` or `"-m", "name"` in a command list
# Files that import a whole package by name at run time (importlib), so the static closure takes all of it.
DYNAMIC = {"selfcal_ros/cli.py": "selfcal_ros/commands"}
WHOLE_TREE = {"reliability.py"}  # the suite's record: its tests run every part of selfcal_ros/


def recorded_commit(doc: Any) -> str | None:
    """The commit a results document was measured at, or None."""
    if not isinstance(doc, dict):
        return None
    commit = doc.get("commit") or (doc.get("meta") or {}).get("git")
    return str(commit) if commit else None


def script_of(doc: Any, repo: Path = REPO) -> Path | None:
    """The bench script a results document's command ran, or None (no bench/*.py in it). A document without a
    command of its own (node.json: one section per part) takes its sections' script when they all name one."""
    if not isinstance(doc, dict):
        return None
    command = doc.get("command") or (doc.get("meta") or {}).get("command")
    if command is None:
        scripts = {script_of(sec, repo) for sec in doc.values() if isinstance(sec, dict)}
        return scripts.pop() if len(scripts) == 1 else None
    for token in str(command).split():
        path = repo / token
        if token.startswith("bench/") and token.endswith(".py") and path.is_file():
            return path
    return None


def _module_file(name: str, repo: Path) -> Path | None:
    base = repo / Path(*name.split("."))
    for path in (base.with_suffix(".py"), base / "__init__.py"):
        if path.is_file():
            return path
    return None


def _imports(path: Path, repo: Path) -> set[Path]:
    """The selfcal_ros/ and bench/ files that `path`'s import statements (anywhere in it) load, packages'
    __init__ included."""
    tree = ast.parse(path.read_text())
    package = path.parent.relative_to(repo).parts if path.is_relative_to(repo / CODE) else ()
    names: list[str] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parent = package[:len(package) - node.level + 1]
                base = ".".join([*parent, *([node.module] if node.module else [])])
            else:
                base = node.module or ""
            names.append(base)
            names += [f"{base}.{a.name}" for a in node.names]    # `from pkg import module`
    found: set[Path] = set()
    for name in names:
        if name.split(".")[0] == CODE:
            parts = name.split(".")
            found |= {f for i in range(1, len(parts) + 1) if (f := _module_file(".".join(parts[:i]), repo))}
        elif "." not in name and (repo / "bench" / f"{name}.py").is_file():
            found.add(repo / "bench" / f"{name}.py")             # a bench helper module (measure, colmap, ...)
    return found


def _is_doc(name: str) -> bool:
    """A document of selfcal_ros/ (MODEL.md): no result depends on it."""
    return name.endswith(".md")


@lru_cache(maxsize=None)     # one parse of the closure per bench script: report.py marks every result
def depends_on(script: Path, repo: Path = REPO) -> frozenset[str]:
    """The selfcal_ros/ files (repo-relative) a bench script runs: the static import closure of the script, of the
    bench modules it imports, and of the entry points it starts as processes, plus every non-Python file of
    selfcal_ros/ (the bundled model, the shipped lists) but its documents (*.md)."""
    todo, seen = [script], set()
    while todo:
        path = todo.pop()
        if path in seen:
            continue
        seen.add(path)
        todo += _imports(path, repo)
        rel = path.relative_to(repo).as_posix()
        if rel.startswith("bench/"):
            text = path.read_text()
            todo += [repo / f for name, f in ENTRY_POINTS.items() if re.search(START.format(re.escape(name)), text)]
        if rel in DYNAMIC:
            todo += sorted((repo / DYNAMIC[rel]).glob("*.py"))
    code = {p.relative_to(repo).as_posix() for p in seen if p.is_relative_to(repo / CODE)}
    data = {p.relative_to(repo).as_posix() for p in (repo / CODE).rglob("*")
            if p.is_file() and p.suffix not in (".py", ".pyc") and not _is_doc(p.name) and "__pycache__" not in p.parts}
    return frozenset(code | data)


def code_of(doc: Any, repo: Path = REPO) -> frozenset[str] | None:
    """The selfcal_ros/ files a result depends on, or None for all of selfcal_ros/."""
    script = script_of(doc, repo)
    if script is None or script.name in WHOLE_TREE:
        return None
    return depends_on(script, repo)


def status(commit: str | None, repo: Path = REPO, files: frozenset[str] | None = None,
           until: str = "HEAD") -> tuple[str, int]:
    """("current" | "stale" | "unknown", files changed from `commit` to `until` (-1 when not known)), counting the
    files of selfcal_ros/ in `files` (None: all of them), documents (*.md) aside."""
    if not commit:
        return "stale", -1
    known = subprocess.run(["git", "cat-file", "-e", f"{commit}^{{commit}}"], cwd=repo, capture_output=True)
    if known.returncode != 0:
        return "unknown", -1
    diff = subprocess.run(["git", "diff", "--name-only", commit, until, "--", CODE], cwd=repo,
                          capture_output=True, text=True)
    changed = {line.strip() for line in diff.stdout.splitlines() if line.strip() and not _is_doc(line.strip())}
    if files is not None:
        changed &= files
    return ("current" if not changed else "stale"), len(changed)


def result_status(doc: Any, repo: Path = REPO) -> tuple[str, int]:
    """`status` of a results document, over the code it depends on (`code_of`)."""
    return status(recorded_commit(doc), repo, code_of(doc, repo))


def mark(source: str, doc: Any, repo: Path = REPO) -> str:
    """The freshness line of a results section: `> measured at <commit> (<source>): current | **stale** ...`."""
    commit = recorded_commit(doc)
    files = code_of(doc, repo)
    state, changed = status(commit, repo, files)
    short = commit[:7] if commit else "no recorded commit"
    scope = "selfcal_ros/" if files is None else f"the {len(files)} file(s) of selfcal_ros/ its bench runs"
    count = f"{changed} file(s) of selfcal_ros/" if files is None else f"{changed} of {scope}"
    text = {"current": f"current ({scope} unchanged since)",
            "stale": (f"**stale**: {count} changed since" if changed >= 0
                      else "**stale**: no commit recorded, so not comparable with the code"),
            "unknown": "unknown here (this clone lacks that commit)"}[state]
    return f"{MARK} `{short}` (`{source}`): {text}"
