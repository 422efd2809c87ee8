"""Settings declared once: dataclass fields that carry their parameter metadata.

A setting is one field declared with :func:`setting`: its name (also the ROS parameter's name),
its default, its description with the unit, the group it is listed under, its choices and its
bounds. Everything else is derived from that declaration: the node's declared parameters and the
parameter table of docs/ros_interface.md (:func:`parameter_specs`), the conversion of parameter
values into the dataclass (:func:`from_values`) and the per-field checks (:func:`check_fields`).
Values are in the parameter's units (metres, radians, seconds); a tuple field is a list parameter.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from dataclasses import MISSING, dataclass, field, fields
from typing import Any

import numpy as np

from pgo_chordal.core.errors import PgoError

__all__ = ["GROUPS", "ParameterSpec", "check_fields", "from_values", "invalid", "parameter_specs", "setting"]

GROUPS = ("frames", "keyframes", "stamp matching", "odometry edge covariance", "odometry discontinuities",
          "loop closures", "solver", "wrong loop closures", "outputs", "logging", "crash safety")
"""The order in which parameters are declared and documented."""
_METADATA_KEY = "parameter"


@dataclass(frozen=True)
class ParameterSpec:
    """One parameter: its name, default as a parameter value (which fixes its ROS type) and description."""

    name: str
    default: Any
    description: str
    group: str
    choices: tuple[str, ...] = ()
    minimum: float | None = None
    """Lower bound, included unless :attr:`strict`."""
    strict: bool = False
    maximum: float | None = None
    """Upper bound, included unless :attr:`strict_maximum`."""
    strict_maximum: bool = False

    @property
    def text(self) -> str:
        """The description with the choices, as declared and documented."""
        return self.description + (f" One of: {', '.join(self.choices)}." if self.choices else "")

    @property
    def kind(self) -> type:
        """The type of the value (of each element, for a list parameter): bool, int, float or str."""
        return type(self.default[0]) if isinstance(self.default, list) else type(self.default)

    @property
    def allowed(self) -> str:
        """The values allowed, in words (the error messages name it): ``"a finite number >= 0"``."""
        if self.choices:
            return f"one of {', '.join(self.choices)}"
        kind = self.kind
        if kind is bool:
            return "true or false"
        if kind is str:
            return "a string"
        noun = "integer" if kind is int else "finite number"
        low = None if self.minimum is None else f"{'>' if self.strict else '>='} {self.minimum:g}"
        high = None if self.maximum is None else f"{'<' if self.strict_maximum else '<='} {self.maximum:g}"
        if low is not None and high is not None:
            bounds = (f" in {'(' if self.strict else '['}{self.minimum:g}, {self.maximum:g}"
                      f"{')' if self.strict_maximum else ']'}")
        else:
            bounds = "" if low is None and high is None else f" {low or high}"
        if isinstance(self.default, list):
            return f"a list of {len(self.default)} {noun}s" + (f", each{bounds}" if bounds else "")
        return f"{'an' if kind is int else 'a'} {noun}{bounds}"

    def convert(self, value: Any) -> Any:
        """``value`` as the field's type (``TypeError`` / ``ValueError`` if it is not one)."""
        if isinstance(self.default, list):
            if isinstance(value, (str, bytes)) or not hasattr(value, "__iter__"):
                raise TypeError(f"expected a list of {len(self.default)} numbers")
            return tuple(_scalar(self.kind, x) for x in value)
        return _scalar(self.kind, value)

    def problem(self, value: Any) -> str | None:
        """Why ``value`` (the field's) is not allowed, or ``None``: the message names :attr:`allowed`."""
        if self.choices:
            return None if value in self.choices else f"must be {self.allowed}, got {value!r}"
        if isinstance(self.default, list):
            ok = isinstance(value, tuple) and len(value) == len(self.default) and all(
                self._scalar_ok(v) for v in value)
        else:
            ok = self._scalar_ok(value)
        return None if ok else f"must be {self.allowed}, got {value!r}"

    def _scalar_ok(self, value: Any) -> bool:
        kind = self.kind
        if kind is bool or kind is str:
            return isinstance(value, kind)
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
            return False
        if kind is int and not isinstance(value, numbers.Integral):
            return False
        if not math.isfinite(value):
            return False
        if self.minimum is not None and not (value > self.minimum if self.strict else value >= self.minimum):
            return False
        return self.maximum is None or (value < self.maximum if self.strict_maximum else value <= self.maximum)


def _scalar(kind: type, value: Any) -> Any:
    """``value`` as ``kind``: no bool for a number or a number for a bool, no fraction for an integer."""
    if kind is bool:
        if not isinstance(value, bool):
            raise TypeError(f"expected true or false, got {value!r}")
        return value
    if kind is str:
        return str(value)
    if isinstance(value, bool):
        raise TypeError(f"expected a number, got {value!r}")
    if kind is int:
        if isinstance(value, float) and not value.is_integer():
            raise ValueError(f"expected an integer, got {value!r}")
        return int(value)
    return float(value)


def setting(default: Any, description: str, *, group: str, choices: tuple[str, ...] = (),
            minimum: float | None = None, above: float | None = None, maximum: float | None = None,
            below: float | None = None):
    """A dataclass field that is a parameter.

    ``minimum`` / ``maximum`` are included bounds, ``above`` / ``below`` excluded ones (of each element of a
    list parameter). A number must also be finite, an integer integral: :func:`check_fields` says so, naming
    the parameter and :attr:`ParameterSpec.allowed`.
    """
    if group not in GROUPS:
        raise ValueError(f"unknown parameter group {group!r}")
    if minimum is not None and above is not None:
        raise ValueError("give minimum or above, not both")
    if maximum is not None and below is not None:
        raise ValueError("give maximum or below, not both")
    meta = {"description": description, "group": group, "choices": tuple(choices),
            "minimum": above if above is not None else minimum, "strict": above is not None,
            "maximum": below if below is not None else maximum, "strict_maximum": below is not None}
    return field(default=default, metadata={_METADATA_KEY: meta})


def parameter_specs(cls) -> tuple[ParameterSpec, ...]:
    """The parameters of a settings dataclass, in field order (fields without :func:`setting` are not)."""
    specs = []
    for f in fields(cls):
        meta = f.metadata.get(_METADATA_KEY)
        if meta is None:
            continue
        if f.default is MISSING:
            raise TypeError(f"{cls.__name__}.{f.name} has no default")
        default = list(f.default) if isinstance(f.default, tuple) else f.default
        specs.append(ParameterSpec(f.name, default, **meta))
    return tuple(specs)


def from_values(cls, values: Mapping[str, Any], **others):
    """``cls`` of parameter values (missing ones take their defaults) plus the non-parameter fields ``others``.

    Raises :class:`PgoError` for a value that is not of the parameter's type or is out of bounds; names
    not of ``cls`` are ignored (the caller checks for unknown ones).
    """
    converted = {}
    for spec in parameter_specs(cls):
        if spec.name not in values:
            continue
        try:
            converted[spec.name] = spec.convert(values[spec.name])
        except (TypeError, ValueError) as exc:  # e.g. "-p epsilon:=abc" on a dynamically typed float
            raise invalid(spec.name, f"invalid value of parameter {spec.name}: {values[spec.name]!r} ({exc}); it "
                                     f"must be {spec.allowed}") from None
    instance = cls(**converted, **others)
    check_fields(instance)
    return instance


def check_fields(instance) -> None:
    """Raise :class:`PgoError` naming the first field whose value breaks its type, choices or bounds, and what it
    may be (:func:`invalid`)."""
    for spec in parameter_specs(type(instance)):
        problem = spec.problem(getattr(instance, spec.name))
        if problem is not None:
            raise invalid(spec.name, f"parameter {spec.name} {problem}")


def invalid(name: str, message: str) -> PgoError:
    """The :class:`PgoError` of an invalid setting: ``message`` names it, and its ``parameter`` attribute is ``name``
    (the node turns it into its one line)."""
    exc = PgoError(message)
    exc.parameter = name
    return exc
