"""Message definitions and type hashes as rosbag2's LocalMessageDefinitionSource builds
them from the installed ``share/<pkg>/msg|srv|action`` files (no rclpy), and the header
stamp of serialized messages."""
import functools
import json
import os
import re
import struct

from rl_agent.recording.format import SCHEMA_ENCODING

DEFINITION_DELIMITER = "=" * 80 + "\n"

# A field type at the start of a .msg line ("std_msgs/Header" in "std_msgs/Header header",
# "MultiArrayDimension" in "MultiArrayDimension[] dim"), and an #include of an .idl file.
_MSG_FIELD_TYPE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+", re.ASCII)
_IDL_INCLUDE = re.compile(r'(?:^|\n)#include\s+(?:"|<)([a-zA-Z0-9_/]+)\.idl(?:"|>)', re.ASCII)
_PRIMITIVE_TYPES = frozenset((
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
    "int32", "uint32", "int64", "uint64", "string"))
_ROS_NAME = r"[a-zA-Z][a-zA-Z0-9_]*"
_TYPE_NAME = re.compile(rf"^({_ROS_NAME})/(?:({_ROS_NAME})/)?({_ROS_NAME})$")
_MAX_DEPTH = 50


class DefinitionNotFound(LookupError):
    """No ``.msg`` / ``.idl`` file for a type under the package's share directory."""


def _definition_file(type_name, extension):
    """(package, text) of ``share/<pkg>/<ns>/<Type><extension>`` of ``pkg/Type`` or
    ``pkg/ns/Type`` (ns defaults to msg)."""
    from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
    match = _TYPE_NAME.match(type_name)
    if not match:
        raise ValueError(f"not a ROS type name: {type_name!r}")
    package, namespace, name = match.group(1), match.group(2) or "msg", match.group(3)
    try:
        share = get_package_share_directory(package)
    except (PackageNotFoundError, ValueError):
        raise DefinitionNotFound(type_name) from None
    path = os.path.join(share, namespace, name + extension)
    try:
        with open(path, encoding="utf-8", newline="") as handle:
            return package, handle.read()
    except OSError:
        raise DefinitionNotFound(type_name) from None


def _dependencies(extension, text, package):
    """Sorted type names a definition refers to (rosbag2 keeps them in a std::set)."""
    if extension == ".idl":
        return sorted(set(_IDL_INCLUDE.findall(text)))
    found = set()
    for name in _MSG_FIELD_TYPE.findall(text):
        if name not in _PRIMITIVE_TYPES:
            found.add(name if "/" in name else f"{package}/{name}")
    return sorted(found)


def _full_text(root, extension, label):
    """The root definition followed, depth first, by each dependency not yet written,
    each after a delimiter (80 '=' and ``<label>: <type>``)."""
    seen = set()

    def append(type_name, depth):
        if depth <= 0:
            raise ValueError(f"definition of {root} nests too deep")
        package, text = _definition_file(type_name, extension)
        for dependency in _dependencies(extension, text, package):
            if dependency not in seen:
                seen.add(dependency)
                text += f"\n{DEFINITION_DELIMITER}{label}: {dependency}\n" \
                        + append(dependency, depth - 1)
        return text

    return append(root, _MAX_DEPTH)


@functools.lru_cache(maxsize=None)
def message_definition(type_name):
    """(schema encoding, complete definition text) of a message type, exactly as rosbag2
    Jazzy writes them into a bag: ``ros2msg`` from the ``.msg`` files, else ``ros2idl``
    from the ``.idl`` files, else ``("", "")`` when the type is not installed."""
    try:
        return SCHEMA_ENCODING, _full_text(type_name, ".msg", "MSG")
    except DefinitionNotFound:
        pass
    except ValueError:
        return "", ""
    try:
        return "ros2idl", (f"{DEFINITION_DELIMITER}IDL: {type_name}\n"
                           + _full_text(type_name, ".idl", "IDL"))
    except (DefinitionNotFound, ValueError):
        return "", ""


@functools.lru_cache(maxsize=None)
def type_hash(type_name):
    """The RIHS01 type hash of an installed type (from ``share/<pkg>/msg/<Type>.json``),
    ``""`` when it is not installed."""
    try:
        _, text = _definition_file(type_name, ".json")
        for entry in json.loads(text)["type_hashes"]:
            if entry["type_name"] == type_name:
                return entry["hash_string"]
    except (DefinitionNotFound, ValueError, KeyError, TypeError):
        pass
    return ""


@functools.lru_cache(maxsize=None)
def starts_with_header(type_name):
    """Whether the type's first field is a ``std_msgs/Header`` (its stamp is then the
    first 8 bytes after the CDR encapsulation, see :func:`header_stamp_ns`)."""
    try:
        package, text = _definition_file(type_name, ".msg")
    except (DefinitionNotFound, ValueError):
        return False
    for line in text.splitlines():
        words = line.split("#", 1)[0].split()
        if words:
            field_type = words[0] if "/" in words[0] else f"{package}/{words[0]}"
            return field_type == "std_msgs/Header" and len(words) == 2 and "=" not in line
    return False


_STAMP_LE, _STAMP_BE = struct.Struct("<iI"), struct.Struct(">iI")


def header_stamp_ns(data, default):
    """``header.stamp`` in nanoseconds of serialized CDR ``data`` of a type that
    :func:`starts_with_header`; ``default`` for a short message or a negative stamp."""
    if len(data) < 12:
        return default
    sec, nanosec = (_STAMP_LE if data[1] & 1 else _STAMP_BE).unpack_from(data, 4)
    return sec * 1_000_000_000 + nanosec if sec >= 0 else default
