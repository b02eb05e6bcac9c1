"""Node parameters with their valid values (no plant knowledge): declared, validated at
start and at runtime, described for ``--help``.

A bad value is a :class:`ParameterError` naming the parameter, the value and the valid
values; :func:`cartpole_sim.ros_common.process.run_node` turns it into one line on stderr
and exit code 2.
"""
import math
from dataclasses import dataclass
from typing import Any, Callable, Dict, Iterable, Optional, Tuple


class StartupError(Exception):
    """A node cannot start: :func:`run_node` prints its one-line message and exits 2."""


class ParameterError(StartupError, ValueError):
    """An invalid parameter value; the message names the parameter, value and valid values."""


_TYPE_WORDS = {int: "an integer", float: "a number", str: "a string", bool: "true or false"}


def _describe_value(value):
    if isinstance(value, bool):
        return f"{str(value).lower()} (a bool)"
    if isinstance(value, int):
        return f"{value} (an integer)"
    if isinstance(value, float):
        return f"{value!r} (a number)"
    if isinstance(value, str):
        return f"{value!r} (a string)"
    if value is None:
        return "<unset>"
    return f"{list(value)!r} (a list)"


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: name, default, Python type (int, float, str, bool), the valid values
    (``choices`` or an inclusive ``minimum``/``maximum``; ``exclusive_minimum`` makes the
    minimum strict), whether runtime changes are refused (``read_only``), a description.
    Float parameters accept integers (``-p max_voltage:=5``) and convert them."""

    name: str
    default: Any
    type: type
    choices: Tuple = ()
    minimum: Optional[float] = None
    maximum: Optional[float] = None
    exclusive_minimum: bool = False
    read_only: bool = False
    description: str = ""

    def valid_values(self):
        """The valid values in words, e.g. 'quanser_v19, physical' or 'an integer >= 1'."""
        if self.choices:
            return ", ".join(str(c) for c in self.choices)
        words = _TYPE_WORDS[self.type]
        if self.type is float:
            words = "a finite number"
        low = None
        if self.minimum is not None:
            low = f"{'>' if self.exclusive_minimum else '>='} {self.minimum:g}"
        if low and self.maximum is not None and not self.exclusive_minimum:
            return f"{words} from {self.minimum:g} to {self.maximum:g}"
        parts = [p for p in (low, None if self.maximum is None else f"<= {self.maximum:g}") if p]
        return f"{words} {' and '.join(parts)}" if parts else words

    def error(self, value):
        return ParameterError(f"invalid value {_describe_value(value)} for parameter "
                              f"'{self.name}'; valid values: {self.valid_values()}")

    def check(self, value):
        """The value converted to :attr:`type`; :class:`ParameterError` when it is invalid."""
        given = value
        if self.type is float and type(value) is int:
            value = float(value)
        if type(value) is not self.type:
            raise self.error(given)
        if self.type is float and not math.isfinite(value):
            raise self.error(given)
        if self.choices and value not in self.choices:
            raise self.error(given)
        if self.minimum is not None and (value <= self.minimum if self.exclusive_minimum
                                         else value < self.minimum):
            raise self.error(given)
        if self.maximum is not None and value > self.maximum:
            raise self.error(given)
        return value

    def descriptor(self):
        from rcl_interfaces.msg import ParameterDescriptor
        return ParameterDescriptor(
            name=self.name, description=self.description, read_only=self.read_only,
            # Typing is ours (ParamSpec.check): it lets float parameters take integers and
            # gives every type mismatch the same one-line message as a bad value.
            dynamic_typing=True,
            additional_constraints=f"valid values: {self.valid_values()}")


def declare_parameters(node, specs: Iterable[ParamSpec]) -> Dict[str, Any]:
    """Declare every spec on ``node`` (overrides from ``--ros-args`` win over the defaults)
    and return {name: checked value}. Raises :class:`ParameterError` for the first bad one.
    Call :func:`add_parameter_validation` afterwards to keep validating at runtime."""
    values = {}
    for spec in specs:
        parameter = node.declare_parameter(spec.name, spec.default, spec.descriptor())
        values[spec.name] = spec.check(parameter.value)
    return values


def parameter_overrides(node):
    """{name: rclpy Parameter} of every ``-p name:=value`` given to ``node``, declared or not.

    rclpy has no public API for the overrides of parameters a node has not declared (the
    only one, ``automatically_declare_parameters_from_overrides``, declares them all with
    fixed types and no read-only flags), so this reads the node's private
    ``_parameter_overrides``, here and nowhere else."""
    return dict(node._parameter_overrides)


def unknown_parameter_overrides(node, specs: Iterable[ParamSpec]):
    """Names given with ``-p`` that the node does not declare (typos, mostly)."""
    known = {spec.name for spec in specs} | {"use_sim_time"}
    return sorted(name for name in parameter_overrides(node)
                  if name not in known and not name.startswith("qos_overrides."))


def add_parameter_validation(node, specs: Iterable[ParamSpec],
                             apply: Optional[Callable[[Dict[str, Any]], None]] = None):
    """Validate runtime parameter changes: an on-set callback rejects a bad value with the
    :class:`ParameterError` message as reason (read-only ones are refused by rclpy itself);
    after a successful set, ``apply({name: checked value})`` is called."""
    from rcl_interfaces.msg import SetParametersResult
    by_name = {spec.name: spec for spec in specs}

    def validate(parameters):
        for parameter in parameters:
            spec = by_name.get(parameter.name)
            if spec is None:
                continue
            if spec.read_only:
                return SetParametersResult(
                    successful=False, reason=f"parameter '{spec.name}' is read-only; set it "
                                             "at start with --ros-args -p")
            try:
                spec.check(parameter.value)
            except ParameterError as error:
                return SetParametersResult(successful=False, reason=str(error))
        return SetParametersResult(successful=True)

    def applied(parameters):
        changes = {p.name: by_name[p.name].check(p.value) for p in parameters if p.name in by_name}
        if changes and apply is not None:
            apply(changes)

    node.add_on_set_parameters_callback(validate)
    node.add_post_set_parameters_callback(applied)
    return validate


def parameter_help(specs: Iterable[ParamSpec]):
    """Lines describing parameters for a ``--help`` text."""
    lines = []
    for spec in specs:
        default = str(spec.default).lower() if isinstance(spec.default, bool) else spec.default
        flags = ", read-only" if spec.read_only else ""
        lines.append(f"  {spec.name:14} {spec.valid_values()} (default {default}{flags})")
        if spec.description:
            lines.append(f"  {'':14} {spec.description}")
    return "\n".join(lines)
