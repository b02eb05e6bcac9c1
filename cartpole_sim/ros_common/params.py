"""Node parameters with their valid values (no plant knowledge): declared, validated at
start and at runtime, described for ``--help``.

A bad value or an unknown name is a :class:`ParameterError` naming the parameter, the
value and the valid values; :func:`cartpole_sim.ros_common.process.run_node` turns it into
one line on stderr and exit code 2. Launchers check their own ``-p name:=value`` texts
against the same specs with :func:`check_texts`.
"""
import array
import math
import os
import re
from dataclasses import dataclass
from typing import Any, Callable, Collection, Dict, Iterable, Mapping, Optional, Tuple

# Upper bounds shared by several nodes' parameters (each with its reason).
THREADS_MAX = len(os.sched_getaffinity(0))   # torch threads beyond this process's CPUs contend
TIMEOUT_MAX = 3600.0                         # s; a longer silence is a hang, not a wait
SEED_MAX = 2**32 - 1                         # numpy's legacy and torch's seed range
EPISODES_MAX = 10_000                        # of one evaluation (controller, run): ~a day
PARTICIPANTS_MAX = 100    # Fast DDS gives a host ~120 participants (processes) per domain


class StartupError(Exception):
    """A node cannot start: :func:`run_node` prints its one-line message and exits 2."""


class ParameterError(StartupError, ValueError):
    """An invalid parameter value; the message names the parameter, value and valid values."""


_TYPE_WORDS = {int: "an integer", float: "a number", str: "a string", bool: "true or false",
               list: "names (a string array or comma-separated)"}
ROS_OWN_PARAMETERS = ("use_sim_time", "start_type_description_service")   # on every node
_INTEGER = re.compile(r"[+-]?[0-9]+")
LIST_SHOWN = 3                               # items of a long list an error message shows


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
    items = list(value)
    if len(items) > LIST_SHOWN:
        return f"{repr(items[:LIST_SHOWN])[:-1]}, …] (a list of {len(items)})"
    return f"{items!r} (a list)"


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: name, default, Python type (int, float, str, bool, list), the valid
    values (``choices`` or an inclusive ``minimum``/``maximum``; ``exclusive_minimum``
    makes the minimum strict), whether runtime changes are refused (``read_only``), a
    description. Float parameters accept integers (``-p max_voltage:=5``) and convert
    them. A list parameter is names: a ROS string array or one comma-separated string,
    checked into a list of non-empty stripped strings; its ``minimum``/``maximum`` bound
    how many."""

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
            return ", ".join(str(c) if c != "" else "''" for c in self.choices)
        words = _TYPE_WORDS[self.type]
        if self.type is float:
            words = "a finite number"
        if self.type is list and self.minimum is not None and self.maximum is not None:
            return f"{words}, {self.minimum:g} to {self.maximum:g} of them"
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
        if self.type is list:
            return self._check_names(value)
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

    def _check_names(self, value):
        if isinstance(value, str):
            items = value.split(",")
        elif isinstance(value, (list, tuple, array.array)):
            items = list(value)
        else:
            raise self.error(value)
        if not all(isinstance(item, str) for item in items):
            raise self.error(value)
        names = [item.strip() for item in items if item.strip()]
        if (self.minimum is not None and len(names) < self.minimum) or \
                (self.maximum is not None and len(names) > self.maximum):
            raise self.error(value)
        return names

    def parse(self, text):
        """The value of ``-p name:=text`` for a launcher's own parameter, read as ROS reads
        it (``true``/``false``, an integer, a number, else the text; a string or list
        parameter keeps the text): :meth:`check` it afterwards."""
        if self.type in (str, list):
            return text
        if text in ("true", "false"):
            return text == "true"
        if _INTEGER.fullmatch(text):
            return int(text)
        try:
            return float(text)
        except ValueError:
            return text

    def descriptor(self):
        from rcl_interfaces.msg import ParameterDescriptor
        return ParameterDescriptor(
            name=self.name, description=self.description, read_only=self.read_only,
            # Typing is ours (ParamSpec.check): it lets float parameters take integers and
            # gives every type mismatch the same one-line message as a bad value.
            dynamic_typing=True,
            additional_constraints=f"valid values: {self.valid_values()}")


def refuse_unknown(names: Iterable[str], specs: Iterable[ParamSpec],
                   also_known: Collection[str] = (), also_known_is: str = ""):
    """:class:`ParameterError` for the first of ``names`` that is no spec's name (nor in
    ``also_known``, nor rclpy's own): the one message every node and launcher gives for a
    typo. It lists the valid names, ``also_known`` as the words ``also_known_is`` if
    given."""
    valid = [spec.name for spec in specs] + ([] if also_known_is else list(also_known))
    known = set(valid) | set(also_known) | set(ROS_OWN_PARAMETERS)
    unknown = sorted(name for name in names
                     if name not in known and not name.startswith("qos_overrides."))
    if unknown:
        raise ParameterError(f"unknown parameter '{unknown[0]}'; valid: {', '.join(valid)}"
                             + (f" or {also_known_is}" if also_known_is else ""))


def declare_parameters(node, specs: Iterable[ParamSpec], also_known: Collection[str] = (),
                       also_known_is: str = "") -> Dict[str, Any]:
    """Declare every spec on ``node`` (overrides from ``--ros-args`` win over the defaults)
    and return {name: checked value}. Raises :class:`ParameterError` for an override of
    an unknown name (:func:`refuse_unknown`; ``also_known`` are names the node reads
    otherwise, e.g. with :func:`parameter_overrides`) or for the first bad value. Call
    :func:`add_parameter_validation` afterwards to keep validating at runtime."""
    specs = tuple(specs)
    refuse_unknown(parameter_overrides(node), specs, also_known, also_known_is)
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


def check_texts(specs: Iterable[ParamSpec], texts: Mapping[str, str]) -> Dict[str, Any]:
    """A launcher's own parameters: {name: checked value} of every spec, from its text in
    ``texts`` ({name: text of -p name:=text}) or its default; :class:`ParameterError` for
    the first bad one. Names of ``texts`` that are no spec's are left to the caller."""
    return {spec.name: spec.check(spec.parse(texts[spec.name]) if spec.name in texts
                                  else spec.default)
            for spec in specs}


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


def launcher_usage(command, specs: Iterable[ParamSpec], more=""):
    """The one-line usage of a launcher whose own parameters are ``specs``."""
    def form(spec):
        if spec.type is bool:
            return "true|false"
        if spec.choices and len(spec.choices) <= 3:
            return "|".join(str(choice) for choice in spec.choices)
        return spec.name.upper()
    options = " ".join([f"-p {spec.name}:={form(spec)}" for spec in specs] + [more] * bool(more))
    return f"usage: {command} [--ros-args {options}]"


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
