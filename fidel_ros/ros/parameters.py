"""Parameter descriptors for the fidel_ros nodes (monitor and stop bridge)."""

from __future__ import annotations

from typing import Any

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType

_KINDS = {bool: ParameterType.PARAMETER_BOOL, int: ParameterType.PARAMETER_INTEGER,
          float: ParameterType.PARAMETER_DOUBLE, str: ParameterType.PARAMETER_STRING}


def descriptor(text: str, default: Any, runtime: bool = False,
               float_range: tuple[float, float] | None = None,
               int_range: tuple[int, int] | None = None,
               constraints: str = '') -> ParameterDescriptor:
    """A typed descriptor (the type of ``default``), read-only unless ``runtime``."""
    desc = ParameterDescriptor(description=text, type=_KINDS[type(default)],
                               read_only=not runtime, additional_constraints=constraints)
    if float_range is not None:
        desc.floating_point_range = [FloatingPointRange(
            from_value=float_range[0], to_value=float_range[1], step=0.0)]
    if int_range is not None:
        desc.integer_range = [IntegerRange(
            from_value=int_range[0], to_value=int_range[1], step=1)]
    return desc
