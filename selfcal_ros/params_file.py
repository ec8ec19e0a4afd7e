"""A `--params-file` checked before rcl reads it: rcl reports a missing or broken file with a traceback-worthy
error naming C files; this says what is wrong in one line."""
from __future__ import annotations

from typing import Any

from selfcal_ros.errors import UserError


def check_params_files(argv: list[str]) -> None:
    """Every `--params-file PATH` in argv is readable YAML with the ROS 2 layout (UserError otherwise)."""
    import yaml

    for flag, path in zip(argv, argv[1:]):
        if flag != "--params-file":
            continue
        try:
            with open(path, encoding="utf-8") as f:
                doc = yaml.safe_load(f)
        except OSError as e:
            raise UserError(f"cannot read parameter file {path}: {e.strerror}") from None
        except (yaml.YAMLError, UnicodeDecodeError) as e:
            raise UserError(f"parameter file {path} is not valid YAML: {str(e).splitlines()[0]}") from None
        _check_layout(doc, path)


def _check_layout(doc: Any, path: str) -> None:
    """`node: {ros__parameters: {...}}` (namespaces may nest)."""
    if doc is None:
        return
    if not isinstance(doc, dict):
        raise UserError(f"parameter file {path}: expected a mapping of node names, got a {type(doc).__name__}")
    for key, value in doc.items():
        if key == "ros__parameters":
            if not isinstance(value, dict):
                raise UserError(f"parameter file {path}: 'ros__parameters' must be a mapping of names to values")
        elif isinstance(value, dict):
            _check_layout(value, path)
        else:
            raise UserError(f"parameter file {path}: '{key}' must be a node name holding 'ros__parameters'")
