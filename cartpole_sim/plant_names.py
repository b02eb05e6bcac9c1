"""The agent's ``plants`` parameter: the namespaces of the plants it drives (DESIGN §3),
a ROS string array or one comma-separated string, each a namespace, none twice."""
from cartpole_sim.ros_common.names import normalise_namespace
from cartpole_sim.ros_common.params import PARTICIPANTS_MAX, ParameterError, ParamSpec

PLANTS_DEFAULT = ["/cartpole"]


def parse_plants(value):
    """Plant namespaces from a ROS string array or one comma-separated string."""
    names = value.split(",") if isinstance(value, str) else list(value)
    names = [n.strip() for n in names if n.strip()]
    if not names:
        raise ParameterError("parameter 'plants' needs at least one namespace, "
                             "e.g. -p plants:=\"[/cartpole_0, /cartpole_1]\"")
    try:
        return [normalise_namespace(n) for n in names]
    except ValueError as error:
        raise ParameterError(f"invalid value for parameter 'plants': {error}") \
            from None


PLANTS = ParamSpec("plants", PLANTS_DEFAULT, list, minimum=1, maximum=PARTICIPANTS_MAX,
                   description="namespaces of the plants, e.g. \"[/cartpole_0, /cartpole_1]\"")


def checked_plants(value):
    """The namespaces of a checked :data:`PLANTS` value, normalised; ParameterError when
    one is not a namespace or one is named twice."""
    plants = parse_plants(value)
    twice = sorted({ns for ns in plants if plants.count(ns) > 1})
    if twice:
        raise ParameterError(f"invalid value for parameter 'plants': {twice[0]} is named "
                             "twice; every plant must be a process of its own")
    return plants
