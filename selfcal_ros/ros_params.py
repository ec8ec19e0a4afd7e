"""Declare the parameter table of `selfcal_ros.params` on an rclpy node, with descriptions, ranges and checks."""
from __future__ import annotations

from typing import Any

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node
from rclpy.parameter import Parameter

from selfcal_ros.errors import UserError
from selfcal_ros.params import PARAMS, SPECS, check_value


def _descriptor(spec) -> ParameterDescriptor:
    d = ParameterDescriptor(description=spec.description, read_only=spec.read_only)
    if spec.choices:
        d.additional_constraints = "one of: " + ", ".join(spec.choices)
    if spec.min is not None and isinstance(spec.default, float):
        d.floating_point_range = [FloatingPointRange(from_value=float(spec.min), to_value=float(spec.max))]
    elif spec.min is not None and isinstance(spec.default, int) and not isinstance(spec.default, bool):
        d.integer_range = [IntegerRange(from_value=int(spec.min), to_value=int(spec.max), step=spec.step or 1)]
    return d


def _override(node: Node, name: str) -> Any:
    """The value given on the command line / params file for `name` (only to name it in an error)."""
    p = node._parameter_overrides.get(name)  # noqa: SLF001 - rclpy keeps overrides only there
    return p.value if p is not None else None


def _widen_int_overrides(node: Node) -> None:
    """`lr_pose: 1` in a YAML file is an int; rclpy would refuse it for a float parameter. Take it as 1.0."""
    overrides = node._parameter_overrides  # noqa: SLF001
    for spec in PARAMS:
        p = overrides.get(spec.name)
        if p is not None and type(spec.default) is float and type(p.value) is int:
            overrides[spec.name] = Parameter(spec.name, value=float(p.value))


def declare_all(node: Node) -> dict[str, Any]:
    """Declare every parameter; overrides from --params-file / -p are checked. Raises UserError on a bad one."""
    _widen_int_overrides(node)
    values: dict[str, Any] = {}
    for spec in PARAMS:
        try:
            p = node.declare_parameter(spec.name, spec.default, _descriptor(spec))
        except InvalidParameterTypeException:
            value = _override(node, spec.name)
            raise UserError(f"parameter '{spec.name}' must be {type(spec.default).__name__}, "
                            f"got {type(value).__name__} {value!r}") from None
        except InvalidParameterValueException:
            check_value(spec.name, _override(node, spec.name))  # raises with the precise reason (range, step)
            raise UserError(f"parameter '{spec.name}' = {_override(node, spec.name)!r} is refused") from None
        values[spec.name] = check_value(spec.name, p.value)
    return values


def unknown_overrides(node: Node) -> list[str]:
    """Names given on the command line / params file that no one declared (typos: rclpy ignores them silently)."""
    return sorted(n for n in node._parameter_overrides  # noqa: SLF001
                  if not node.has_parameter(n) and not n.startswith("qos_overrides."))


def make_set_callback(on_change):
    """A set-parameters callback that validates with `check_value` and hands accepted values to `on_change`."""

    def callback(params) -> SetParametersResult:
        updates = {}
        for p in params:
            if p.name not in SPECS:
                continue  # rclpy's own (use_sim_time, ...)
            try:
                updates[p.name] = check_value(p.name, p.value)
            except UserError as e:
                return SetParametersResult(successful=False, reason=str(e))
        on_change(updates)
        return SetParametersResult(successful=True)

    return callback
