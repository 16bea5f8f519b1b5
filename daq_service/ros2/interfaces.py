"""The ROS 2 interfaces the service speaks, their type hashes and their CDR, from one typestore.

rosbags' typestore for Jazzy holds the common interfaces (std_msgs, geometry_msgs, sensor_msgs,
service_msgs) with their RIHS01 hashes as the ROS distribution computes them; what it lacks is
shipped here as .msg/.srv files (``interfaces/``) and registered: crtk_msgs' OperatingState and
StringStamped, std_srvs' Trigger.

A service's hash is that of its type description: request, response and event messages
(``<Srv>_Event``: a ``service_msgs/ServiceEventInfo`` and a request and a response of at most one
each). rosidl turns a .msg ``char`` into ``uint8``; rosbags' own copy of ServiceEventInfo keeps its
``char[16]``, which hashes differently, so a service's hash is computed in a typestore of its own
where ``client_gid`` is ``uint8[16]`` (known answer: std_srvs/srv/Trigger, tested)."""

from __future__ import annotations

from functools import cache
from importlib import resources
from typing import Any

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

MESSAGES = ("crtk_msgs/msg/OperatingState", "crtk_msgs/msg/StringStamped")
SERVICES = ("std_srvs/srv/Trigger",)

_EVENT_INFO = "uint8 event_type\nbuiltin_interfaces/msg/Time stamp\nuint8[16] client_gid\nint64 sequence_number"


def _text(relpath: str) -> str:
    return (resources.files("daq_service.ros2") / "interfaces" / relpath).read_text(encoding="utf-8")


def _named(text: str, name: str) -> dict[str, Any]:
    """``get_types_from_msg`` for a service's part: it files ``pkg/srv/X`` as ``pkg/srv/msg/X``."""

    def fix(x: Any) -> Any:
        if isinstance(x, str):
            return x.replace("/srv/msg/", "/srv/")
        if isinstance(x, tuple | list):
            return type(x)(fix(i) for i in x)
        return x

    return {fix(k): fix(v) for k, v in get_types_from_msg(text, name).items()}


def _service_types(srv: str) -> dict[str, Any]:
    """A service's request, response, event and description types, from its .srv file."""
    request, _, response = _text(f"{srv}.srv").partition("\n---")
    types = {**_named(request, f"{srv}_Request"), **_named(response, f"{srv}_Response")}
    types |= _named(
        f"service_msgs/msg/ServiceEventInfo info\n{srv}_Request[<=1] request\n{srv}_Response[<=1] response",
        f"{srv}_Event",
    )
    types |= _named(f"{srv}_Request request_message\n{srv}_Response response_message\n{srv}_Event event_message", srv)
    return types


@cache
def typestore() -> Typestore:
    """Jazzy's interfaces, with ours registered: what every encoder and decoder here uses."""
    store = get_typestore(Stores.ROS2_JAZZY)
    types: dict[str, Any] = {}
    for name in MESSAGES:
        types |= get_types_from_msg(_text(f"{name}.msg"), name)
    for srv in SERVICES:
        types |= _service_types(srv)
    store.register(types)
    return store


@cache
def _service_hash_store() -> Typestore:
    store = get_typestore(Stores.EMPTY)
    store.register(get_types_from_msg("int32 sec\nuint32 nanosec", "builtin_interfaces/msg/Time"))
    store.register(get_types_from_msg(_EVENT_INFO, "service_msgs/msg/ServiceEventInfo"))
    for srv in SERVICES:
        store.register(_service_types(srv))
    return store


@cache
def type_hash(name: str) -> str:
    """RIHS01 hash of a message or service type, as ROS 2 (Jazzy and later) computes it."""
    if "/srv/" in name and not name.endswith(("_Request", "_Response", "_Event")):
        return _service_hash_store().hash_rihs01(name)
    return typestore().hash_rihs01(name)


def dds_name(name: str) -> str:
    """``geometry_msgs/msg/WrenchStamped`` -> ``geometry_msgs::msg::dds_::WrenchStamped_``, the type
    name rmw_zenoh puts in keys and liveliness tokens."""
    pkg, kind, short = name.split("/")
    return f"{pkg}::{kind}::dds_::{short}_"


@cache
def msgdef(name: str) -> str:
    """The message's definition with its dependencies, as MCAP's ``ros2msg`` schema encoding and
    rosbag2 write it."""
    text, _ = typestore().generate_msgdef(name, ros_version=2)
    return text


def serialize(message: Any) -> bytes:
    """CDR, little-endian, with its 4-byte encapsulation header: what rmw_zenoh and MCAP carry."""
    return bytes(typestore().serialize_cdr(message, message.__msgtype__))


def deserialize(data: bytes | memoryview, name: str) -> Any:
    return typestore().deserialize_cdr(bytes(data), name)
