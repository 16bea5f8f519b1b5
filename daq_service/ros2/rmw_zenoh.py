"""The service as a ROS 2 node on rmw_zenoh (Jazzy and later), with no bridge and no ROS installed.

What rmw_zenoh_cpp puts on zenoh, and so what this puts (``docs/design.md`` of ros2/rmw_zenoh):

    data         <domain>/<topic without its leading />/<DDS type name>/<RIHS01 type hash>
                 e.g. 0/miri/bench/measured_cf/geometry_msgs::msg::dds_::WrenchStamped_/RIHS01_8dc3...
                 payload: CDR little-endian with its 4-byte header; attachment (33 bytes, zenoh-ext's
                 serialisation): int64 sequence number (from 1, per publisher), int64 source timestamp
                 (ns since the epoch), the 16-byte GID (length-prefixed; XXH3-128 of the publisher's
                 liveliness token, as rmw_zenoh makes it)
    liveliness   @ros2_lv/<domain>/<zid>/<node id>/<entity id>/<kind>/<enclave>/<namespace>/<node>
                 [/<topic>/<type>/<hash>/<qos>], "/" written "%", kind NN (node), MP (publisher),
                 SS (service server); what ``ros2 node list`` and ``ros2 topic list`` read
    services     a queryable on the data key's scheme; the request's attachment names the client's
                 sequence number and GID, and the reply carries them back

The node is ``miri_daq`` in the namespace ``/miri/<device>``: topics ``/miri/<device>/measured_cf``
and so on (``daq_service.ros2.messages``), the service ``/miri/<device>/tare`` (std_srvs/srv/Trigger).
Publishers use ROS 2's default QoS (reliable, volatile, keep last 10), which ``ros2 topic echo``
matches. Every publisher uses congestion control DROP, as rmw_zenoh's do for a keep-last history
(and as the JSON measured streams do): a ROS subscriber whose link stays full loses samples of its
own (gaps in the attachment's sequence numbers) and holds up neither the loop nor anyone else.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import xxhash
import zenoh
from zenoh.ext import Int64, z_deserialize, z_serialize

from daq_service.reading import Reading
from daq_service.ros2.interfaces import dds_name, deserialize, serialize, type_hash, typestore
from daq_service.ros2.messages import TYPES, CdrEncoder, RosEncoder
from daq_service.sinks.filters import LowPass

log = logging.getLogger(__name__)

NODE_NAME = "miri_daq"
DEFAULT_QOS = "::,10:,:,:,,"  # reliable, volatile, keep last 10: every field at ROS 2's default
TARE_TYPE = "std_srvs/srv/Trigger"
STATE_PERIOD_S = 1.0


def mangle(name: str) -> str:
    """A ROS name in a liveliness token: "/" is "%" (and an empty one is "%")."""
    return name.replace("/", "%") or "%"


def data_key(domain_id: int, name: str, type_name: str) -> str:
    return f"{domain_id}/{name.lstrip('/')}/{dds_name(type_name)}/{type_hash(type_name)}"


def attachment(seq: int, t_ns: int, gid: bytes) -> zenoh.ZBytes:
    return z_serialize((Int64(seq), Int64(t_ns), gid))


def read_attachment(att: zenoh.ZBytes) -> tuple[int, int, bytes]:
    seq, t_ns, gid = z_deserialize(tuple[Int64, Int64, bytes], att)
    return int(seq), int(t_ns), bytes(gid)


def gid(token: str) -> bytes:
    """An entity's GID as rmw_zenoh makes it (``liveliness_utils.cpp``, ``Entity``): XXH3's 128-bit
    hash of its liveliness token, the low 64 bits then the high 64, each as the host (little-endian)
    lays it out. What ``ros2 topic info -v`` shows for the publisher, and what its subscribers get."""
    h = xxhash.xxh3_128_intdigest(token.encode())
    return (h & (2**64 - 1)).to_bytes(8, "little") + (h >> 64).to_bytes(8, "little")


class Ros2Node:
    """Publishes every reading as ROS 2 messages and answers the tare service. A sink, run in the
    acquisition loop (``InlineRunner``) as the JSON publisher is: a put only queues in zenoh."""

    name = "ros2"

    def __init__(
        self,
        session: zenoh.Session,
        device_id: str,
        cable_names: tuple[str, ...],
        frame_id: str = "B",
        domain_id: int = 0,
        lowpass: LowPass | None = None,
        state: Callable[[], dict[str, str]] | None = None,
        tare: Callable[[], str] | None = None,
    ) -> None:
        """``state`` gives the operating state (as ``Service._state``); ``tare`` takes one and
        returns what to tell the caller, raising with the reason when it is refused."""
        self.session, self.domain_id = session, domain_id
        self.namespace, self.node_name = f"/miri/{device_id}", NODE_NAME
        self.encoder = RosEncoder(frame_id, cable_names)  # the operating state's (from its thread)
        self.cdr = CdrEncoder(frame_id, cable_names)  # the loop's
        self.lowpass = lowpass
        self._state_fn, self._tare_fn = state, tare
        self.zid = str(session.info.zid())
        self._next_id = 0
        node_id = self._entity_id()
        enclave = "%"
        self._node_prefix = f"@ros2_lv/{domain_id}/{self.zid}/{node_id}"
        self._node_tail = f"{enclave}/{mangle(self.namespace)}/{NODE_NAME}"
        self._tokens = [session.liveliness().declare_token(f"{self._node_prefix}/{node_id}/NN/{self._node_tail}")]
        topics = ["measured_cf", "measured_cp", "measured_js", "operating_state"]
        if lowpass is not None:
            topics.insert(1, "measured_cf_filtered")
        self._pub: dict[str, tuple[Any, bytes, list[int]]] = {}
        self._subs: list[Any] = []  # subscribe's
        for topic in topics:
            self._pub[topic] = self._declare_publisher(topic, TYPES[topic])
        self.tare_service = None
        if tare is not None:
            self.tare_service = self._declare_service("tare", TARE_TYPE, self._on_tare)
        self._stop = threading.Event()
        self._state_thread: threading.Thread | None = None
        if state is not None:
            self._state_thread = threading.Thread(target=self._publish_states, daemon=True, name="ros2-state")
            self._state_thread.start()

    def _entity_id(self) -> int:
        self._next_id += 1
        return self._next_id - 1

    def topic(self, name: str) -> str:
        return f"{self.namespace}/{name}"

    def _token(self, entity_id: int, kind: str, name: str, type_name: str) -> str:
        return (
            f"{self._node_prefix}/{entity_id}/{kind}/{self._node_tail}/{mangle(name)}/"
            f"{dds_name(type_name)}/{type_hash(type_name)}/{DEFAULT_QOS}"
        )

    def _declare_publisher(self, topic: str, type_name: str) -> tuple[Any, bytes, list[int]]:
        entity_id, name = self._entity_id(), self.topic(topic)
        # DROP, as rmw_zenoh's publishers of a keep-last history (``rmw_publisher_data.cpp``)
        pub = self.session.declare_publisher(
            data_key(self.domain_id, name, type_name),
            congestion_control=zenoh.CongestionControl.DROP,
            reliability=zenoh.Reliability.RELIABLE,
        )
        token = self._token(entity_id, "MP", name, type_name)
        self._tokens.append(self.session.liveliness().declare_token(token))
        return pub, gid(token), [0]

    def subscribe(self, topic: str, type_name: str, handler: Callable[[zenoh.Sample], None]) -> None:
        """A subscription of this node to ``<namespace>/<topic>`` (what ``ros2 topic info`` lists):
        its data key's subscriber and its liveliness token (kind MS), both undeclared at close."""
        entity_id, name = self._entity_id(), self.topic(topic)
        self._subs.append(self.session.declare_subscriber(data_key(self.domain_id, name, type_name), handler))
        self._tokens.append(self.session.liveliness().declare_token(self._token(entity_id, "MS", name, type_name)))

    def _declare_service(self, service: str, type_name: str, handler: Callable[[zenoh.Query], None]) -> Any:
        entity_id, name = self._entity_id(), self.topic(service)
        token = self._token(entity_id, "SS", name, type_name)
        self._service_gid = gid(token)
        self._service_key = data_key(self.domain_id, name, type_name)
        queryable = self.session.declare_queryable(self._service_key, handler, complete=True)
        self._tokens.append(self.session.liveliness().declare_token(token))
        return queryable

    def _publish(self, topic: str, payload: bytes | bytearray) -> None:
        pub, gid, seq = self._pub[topic]
        seq[0] += 1
        pub.put(payload, attachment=attachment(seq[0], time.time_ns(), gid))

    def handle(self, reading: Reading) -> None:
        enc = self.cdr
        self._publish("measured_cf", enc.wrench(reading))
        if self.lowpass is not None:
            s = reading.sample
            w, valid = self.lowpass.update(
                np.concatenate([reading.force, reading.torque]), reading.valid, s.t_device, s.t_mono
            )
            self._publish("measured_cf_filtered", enc.wrench(reading, w[:3], w[3:], valid))
        self._publish("measured_cp", enc.pose(reading))
        self._publish("measured_js", enc.joint_state(reading))

    def _publish_states(self) -> None:
        state_fn = self._state_fn
        if state_fn is None:
            return
        last, last_t = None, 0.0
        while not self._stop.wait(0.05):
            s = state_fn()
            state = (s["state"], bool(s.get("is_homed", True)), bool(s.get("is_busy", False)))
            now = time.monotonic()
            if state != last or now - last_t > STATE_PERIOD_S:
                message = self.encoder.operating_state(state[0], time.time(), is_homed=state[1], is_busy=state[2])
                self._publish("operating_state", serialize(message))
                last, last_t = state, now

    def _on_tare(self, query: zenoh.Query) -> None:
        """A Trigger request: the tare runs on a thread of its own (it averages for a while), the
        reply carries the client's sequence number and GID back, as rmw_zenoh's clients match it."""
        threading.Thread(target=self._answer_tare, args=(query,), daemon=True, name="ros2-tare").start()

    def _answer_tare(self, query: zenoh.Query) -> None:
        try:
            seq, _, client_gid = read_attachment(query.attachment) if query.attachment is not None else (0, 0, b"")
        except Exception:  # noqa: BLE001 - a request without rmw_zenoh's attachment: answered all the same
            seq, client_gid = 0, b""
        response = typestore().types["std_srvs/srv/Trigger_Response"]
        try:
            if query.payload is not None:
                deserialize(query.payload.to_bytes(), "std_srvs/srv/Trigger_Request")
            assert self._tare_fn is not None  # the service exists only with one
            success, message = True, self._tare_fn()
        except Exception as exc:  # noqa: BLE001 - the reason goes back to the caller, in Trigger's message
            success, message = False, f"tare refused: {exc}"
        log.info("ROS 2 tare: %s", message)
        answer = response(success=success, message=message)
        query.reply(  # on the service's own key, as rmw_zenoh's servers reply
            self._service_key,
            serialize(answer),
            attachment=attachment(seq, time.time_ns(), client_gid or self._service_gid),
        )

    def counters(self) -> dict[str, int]:
        return {}

    def close(self) -> None:
        self._stop.set()
        if self._state_thread is not None:
            self._state_thread.join(1.0)
        if self.tare_service is not None:
            self.tare_service.undeclare()
        for pub, _, _ in self._pub.values():
            pub.undeclare()
        for sub in self._subs:
            sub.undeclare()
        for token in self._tokens:
            token.undeclare()
