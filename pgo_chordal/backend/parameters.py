"""Settings declared once: dataclass fields that carry their parameter metadata.

A setting is one field declared with :func:`setting`: its name (also the ROS parameter's name),
its default, its description with the unit, the group it is listed under, its choices and its
bounds. Everything else is derived from that declaration: the node's declared parameters and the
parameter table of docs/ros_interface.md (:func:`parameter_specs`), the conversion of parameter
values into the dataclass (:func:`from_values`) and the per-field checks (:func:`check_fields`).
Values are in the parameter's units (metres, radians, seconds); a tuple field is a list parameter.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import MISSING, dataclass, field, fields
from typing import Any

from pgo_chordal.core.errors import PgoError

__all__ = ["GROUPS", "ParameterSpec", "check_fields", "from_values", "parameter_specs", "setting"]

GROUPS = ("frames", "keyframes", "stamp matching", "odometry edge covariance", "loop closures", "solver",
          "wrong loop closures", "outputs", "logging", "crash safety")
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

    @property
    def text(self) -> str:
        """The description with the choices, as declared and documented."""
        return self.description + (f" One of: {', '.join(self.choices)}." if self.choices else "")

    def convert(self, value: Any) -> Any:
        """``value`` as the field's type (``TypeError`` / ``ValueError`` if it is not one)."""
        if isinstance(self.default, list):
            return tuple(float(x) for x in value)
        return type(self.default)(value)

    def problem(self, value: Any) -> str | None:
        """Why ``value`` (the field's) is not allowed, or ``None``."""
        if self.choices and value not in self.choices:
            return f"must be one of {', '.join(self.choices)}, got {value!r}"
        if self.minimum is not None:
            ok = value > self.minimum if self.strict else value >= self.minimum
            if not ok:  # also false for nan
                return f"must be {'>' if self.strict else '>='} {self.minimum:g}, got {value!r}"
        return None


def setting(default: Any, description: str, *, group: str, choices: tuple[str, ...] = (),
            minimum: float | None = None, above: float | None = None):
    """A dataclass field that is a parameter: ``minimum`` is an included bound, ``above`` an excluded one."""
    if group not in GROUPS:
        raise ValueError(f"unknown parameter group {group!r}")
    if minimum is not None and above is not None:
        raise ValueError("give minimum or above, not both")
    meta = {"description": description, "group": group, "choices": tuple(choices),
            "minimum": above if above is not None else minimum, "strict": above is not None}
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
            raise PgoError(f"invalid value of parameter {spec.name}: {values[spec.name]!r} ({exc})") from None
    instance = cls(**converted, **others)
    check_fields(instance)
    return instance


def check_fields(instance) -> None:
    """Raise :class:`PgoError` naming the first field whose value breaks its choices or bounds."""
    for spec in parameter_specs(type(instance)):
        problem = spec.problem(getattr(instance, spec.name))
        if problem is not None:
            raise PgoError(f"parameter {spec.name} {problem}")
