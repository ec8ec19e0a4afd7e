"""The package's layers, read from the source (every import statement, module level or inside a function):
core imports only core and errors; the node, the session layer and the evaluation import no training code; no
library module imports the CLI commands."""
from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "selfcal_ros"


def _imports(path: Path, here: str | None = None) -> set[str]:
    """The selfcal_ros modules a file imports (absolute names; relative imports resolved against the file's module
    name `here`, by default from its place in the package)."""
    here = here or ".".join(path.relative_to(PKG.parent).with_suffix("").parts)
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = here.split(".")[:-node.level]
                base = ".".join(parent + ([base] if base else []))
            out |= {base} | {f"{base}.{a.name}" for a in node.names}
    return {m for m in out if m == "selfcal_ros" or m.startswith("selfcal_ros.")}


def _violations(package: str, allowed: tuple[str, ...] = (), forbidden: tuple[str, ...] = ()) -> list[str]:
    root = PKG.joinpath(*package.split(".")[1:])
    files = sorted(root.rglob("*.py")) if root.is_dir() else [root.with_suffix(".py")]
    bad = []
    for f in files:
        for m in _imports(f):
            if allowed and not any(m == a or m.startswith(a + ".") for a in allowed) and m != "selfcal_ros":
                bad.append(f"{f.relative_to(PKG.parent)} imports {m}")
            if any(m == x or m.startswith(x + ".") for x in forbidden):
                bad.append(f"{f.relative_to(PKG.parent)} imports {m}")
    return bad


def test_core_imports_only_core_and_errors():
    assert not _violations("selfcal_ros.core", allowed=("selfcal_ros.core", "selfcal_ros.errors"))


def test_runtime_layers_import_no_training_code_and_no_commands():
    bad = []
    for package in ("selfcal_ros.node", "selfcal_ros.session", "selfcal_ros.replay", "selfcal_ros.loading",
                    "selfcal_ros.evaluate", "selfcal_ros.data"):
        bad += _violations(package, forbidden=("selfcal_ros.train", "selfcal_ros.commands"))
    for package in ("selfcal_ros.train", "selfcal_ros.core", "selfcal_ros.data", "selfcal_ros.evaluate"):
        bad += _violations(package, forbidden=("selfcal_ros.commands", "selfcal_ros.node"))
    assert not bad, bad


def test_the_scan_sees_imports_inside_functions_and_relative_ones(tmp_path):
    """The rule reads function-level imports (where the lazy ones hide) and resolves relative ones."""
    probe = tmp_path / "probe.py"
    probe.write_text("import numpy\n\ndef f():\n    from selfcal_ros.train import loop\n\n"
                     "def g():\n    from ..export import OnnxDepth\n")
    mods = _imports(probe, "selfcal_ros.core.probe")
    assert {"selfcal_ros.train.loop", "selfcal_ros.export.OnnxDepth"} <= mods and "numpy" not in mods
