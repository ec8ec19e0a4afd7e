"""Package layers, checked by parsing the source with `ast` (nothing is imported):
- selfcal_ros/core/** imports nothing of selfcal_ros but selfcal_ros.core.* and selfcal_ros.errors;
- selfcal_ros/node.py does not import selfcal_ros.train.
Every import counts: module level or lazy (inside a function), absolute or relative, and string arguments of
importlib.import_module / __import__.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = "selfcal_ros"
PKG_DIR = REPO / PACKAGE
CORE_ALLOWED = ("selfcal_ros.core", "selfcal_ros.errors")


def module_name(path: Path, root: Path = REPO) -> str:
    """selfcal_ros/core/bundle.py -> "selfcal_ros.core.bundle"; a package's __init__.py -> the package."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _resolve_relative(module: str, is_package: bool, level: int, target: str | None) -> str:
    """The absolute name a relative import `from <level dots><target> import ...` in `module` refers to."""
    base = module.split(".") if is_package else module.split(".")[:-1]
    if level > 1:
        base = base[:len(base) - (level - 1)] if level - 1 <= len(base) else []
    return ".".join(base + ([target] if target else []))


def imported_names(source: str, module: str, is_package: bool = False) -> list[tuple[int, str]]:
    """(line, absolute module name) for every import in `source`, the module `module` (lazy ones included).

    `from X import a, b` yields X.a and X.b (a name may be a submodule; for a non-package X the check below still
    sees X itself). String constants given to importlib.import_module / __import__ are imports too."""
    out: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = _resolve_relative(module, is_package, node.level, node.module) if node.level else node.module
            out += [(node.lineno, f"{base}.{a.name}" if a.name != "*" else base) for a in node.names]
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant) \
                and isinstance(node.args[0].value, str):
            f = node.func
            name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else ""
            if name in ("import_module", "__import__"):
                out.append((node.lineno, node.args[0].value))
    return out


def _within(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def core_violation(name: str) -> bool:
    """True when a core module may not import `name`."""
    return _within(name, PACKAGE) and not any(_within(name, p) for p in CORE_ALLOWED)


def node_violation(name: str) -> bool:
    """True when selfcal_ros/node.py may not import `name`."""
    return _within(name, f"{PACKAGE}.train")


def violations(path: Path, rule) -> list[str]:
    """"path:line imports name" for each import in the file at `path` that `rule` rejects."""
    module = module_name(path)
    found = imported_names(path.read_text(encoding="utf-8"), module, path.name == "__init__.py")
    return [f"{path.relative_to(REPO)}:{line} ({module}) imports {name}" for line, name in found if rule(name)]


def test_core_imports_only_core_and_errors():
    files = sorted((PKG_DIR / "core").rglob("*.py"))
    assert len(files) >= 10 and PKG_DIR / "core" / "calibrator.py" in files
    bad = [v for f in files for v in violations(f, core_violation)]
    assert not bad, "selfcal_ros/core may import only selfcal_ros.core.* and selfcal_ros.errors:\n" + "\n".join(bad)


def test_node_does_not_import_train():
    bad = violations(PKG_DIR / "node.py", node_violation)
    assert not bad, "selfcal_ros/node.py may not import selfcal_ros.train:\n" + "\n".join(bad)


# -- the checker itself -------------------------------------------------------------------------------------------
SAMPLE = """
import numpy as np
import selfcal_ros.core.camera
from selfcal_ros.errors import UserError
from selfcal_ros.core import geometry
from . import losses
from .networks import IntrinsicNet
from ..errors import UserError as E2
import selfcal_ros.train
from selfcal_ros import export
from .. import params
from ..data.bags import read_frames

def lazy():
    from selfcal_ros.train import default_model_path
    import importlib
    importlib.import_module("selfcal_ros.node")
"""


def test_checker_resolves_relative_and_lazy_imports():
    names = imported_names(SAMPLE, "selfcal_ros.core.calibrator")
    bad = sorted(n for _, n in names if core_violation(n))
    assert bad == ["selfcal_ros.data.bags.read_frames", "selfcal_ros.export", "selfcal_ros.node",
                   "selfcal_ros.params", "selfcal_ros.train", "selfcal_ros.train.default_model_path"], bad
    ok = {n for _, n in names if not core_violation(n)}
    assert ok == {"numpy", "selfcal_ros.core.camera", "selfcal_ros.errors.UserError", "selfcal_ros.core.geometry",
                  "selfcal_ros.core.losses", "selfcal_ros.core.networks.IntrinsicNet", "importlib"}, ok


@pytest.mark.parametrize("module,is_package,level,target,expected", [
    ("selfcal_ros.core.calib.tracks", False, 1, None, "selfcal_ros.core.calib"),
    ("selfcal_ros.core.calib.tracks", False, 2, "bundle", "selfcal_ros.core.bundle"),
    ("selfcal_ros.core.calib.tracks", False, 3, "train", "selfcal_ros.train"),
    ("selfcal_ros.core.calib", True, 1, "tracks", "selfcal_ros.core.calib.tracks"),
    ("selfcal_ros.core.calib", True, 3, "loading", "selfcal_ros.loading"),
])
def test_relative_import_resolution(module, is_package, level, target, expected):
    assert _resolve_relative(module, is_package, level, target) == expected


def test_node_rule_catches_every_spelling_of_train():
    src = "from selfcal_ros import train\nfrom .train.loop import Trainer\nfrom selfcal_ros.assets_path import x\n"
    bad = [n for _, n in imported_names(src, "selfcal_ros.node") if node_violation(n)]
    assert bad == ["selfcal_ros.train", "selfcal_ros.train.loop.Trainer"], bad
