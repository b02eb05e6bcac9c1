"""ROS names: namespaces and the topic and service names under them (no plant knowledge)."""


def normalise_namespace(namespace):
    """'/cartpole_0' from '/cartpole_0', 'cartpole_0' or '/cartpole_0/'; '/' stays '/'.
    ValueError with the rule when it is not a valid ROS namespace."""
    from rclpy.exceptions import InvalidNamespaceException
    from rclpy.validate_namespace import validate_namespace
    if not isinstance(namespace, str) or not namespace.strip():
        raise ValueError("an absolute ROS namespace such as /cartpole_0")
    ns = "/" + namespace.strip().strip("/")
    try:
        validate_namespace(ns)
    except InvalidNamespaceException as error:
        raise ValueError("an absolute ROS namespace such as /cartpole_0 "
                         f"({str(error).splitlines()[0]})") from None
    return ns


def topic_name(namespace, name):
    """Absolute topic/service name ``<namespace>/<name>`` (namespace '/' gives '/name')."""
    return namespace.rstrip("/") + "/" + name
