"""The service as a ROS 2 node, seen by a decoder that shares no code with the publisher.

What the decoder knows comes from rmw_zenoh's design (its key scheme, its 33-byte attachment, its
liveliness tokens) and from rosbags' own typestore for the CDR and the type hashes: no module of
daq_service is imported to decode. Two hashes are known answers from ROS 2 Jazzy itself
(geometry_msgs/msg/WrenchStamped, std_srvs/srv/Trigger). No ROS 2 with rmw_zenoh can be installed
here (Debian's ROS packages are ROS 1; rmw_zenoh comes from the ROS apt repository), so nothing
runs ``ros2 topic echo`` against it."""

from __future__ import annotations

import json
import struct
import threading
import time

import httpx
import numpy as np
import pytest
import xxhash
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from ..conftest import free_port, wait_until, zenoh_session_to

pytestmark = pytest.mark.hil

WRENCH_HASH = "RIHS01_8dc3deaf06b2ab281f9f9a742a8961c328ca7cec16e3fd6586d3a5c83fa78f77"  # Jazzy's
TRIGGER_HASH = "RIHS01_eeff2cd6fa5ad9d27cdf4dec64818317839b62f212a91e6b5304b634b2062c5f"  # Jazzy's
ATTACHMENT = struct.Struct("<qqB16s")  # seq, source timestamp ns, GID length (16), GID

STORE = get_typestore(Stores.ROS2_JAZZY)
STORE.register(
    get_types_from_msg(
        "std_msgs/Header header\nstring state\nbool is_homed\nbool is_busy", "crtk_msgs/msg/OperatingState"
    )
)
STORE.register(get_types_from_msg("", "std_srvs/msg/Trigger_Request"))
STORE.register(get_types_from_msg("bool success\nstring message", "std_srvs/msg/Trigger_Response"))

TOPICS = {
    "measured_cf": "geometry_msgs/msg/WrenchStamped",
    "measured_cp": "geometry_msgs/msg/PoseStamped",
    "measured_js": "sensor_msgs/msg/JointState",
    "operating_state": "crtk_msgs/msg/OperatingState",
}


def dds(name: str) -> str:
    pkg, kind, short = name.split("/")
    return f"{pkg}::{kind}::dds_::{short}_"


def ros_key(domain: int, device: str, topic: str, type_name: str, type_hash: str) -> str:
    return f"{domain}/miri/{device}/{topic}/{dds(type_name)}/{type_hash}"


def rmw_gid(token: str) -> bytes:
    h = xxhash.xxh3_128_intdigest(token.encode())
    return struct.pack("<QQ", h & (2**64 - 1), h >> 64)


def test_the_gid_hash_is_xxh3_128_as_published():
    # Known answer of XXH3-128 ("hello": low c779cfaa5e523818, high b5e9c1ad071b3e7f), laid out as
    # rmw_zenoh's memcpy of low64 then high64 does on a little-endian host.
    assert rmw_gid("hello") == bytes.fromhex("1838525eaacf79c7" + "7f3e1b07adc1e9b5")


def decode_attachment(sample) -> tuple[int, int, bytes]:
    assert sample.attachment is not None, "rmw_zenoh drops a sample without its attachment"
    raw = sample.attachment.to_bytes()
    assert len(raw) == 33, f"attachment of {len(raw)} bytes, rmw_zenoh's is 33"
    seq, t_ns, gid_len, gid = ATTACHMENT.unpack(raw)
    assert gid_len == 16
    return seq, t_ns, gid


@pytest.fixture
def ros_service(procs):
    port, api = free_port(), free_port()
    ep = f"tcp/127.0.0.1:{port}"
    svc = procs.start(
        "run", "--ros2", "--ros-domain-id", "7", "--schedule", "bench_ii", "--rate", "1000",
        "--zenoh-listen", ep, "--api-port", str(api), "--token", "t0k", "--quiet", "--device-id", "rosbench",
    )  # fmt: skip
    session = zenoh_session_to(ep, svc)
    try:
        yield session, svc, f"http://127.0.0.1:{api}"
    finally:
        session.close()


def test_every_sample_with_its_attachment_and_the_json_streams_forces(ros_service):
    session, _svc, _ = ros_service
    ros: list[tuple[int, int, bytes, object]] = []
    plain: dict[int, dict] = {}
    lock = threading.Lock()
    cf_key = ros_key(7, "rosbench", "measured_cf", TOPICS["measured_cf"], WRENCH_HASH)

    def on_ros(sample):
        seq, t_ns, gid = decode_attachment(sample)
        msg = STORE.deserialize_cdr(sample.payload.to_bytes(), "geometry_msgs/msg/WrenchStamped")
        with lock:
            ros.append((seq, t_ns, gid, msg, str(sample.key_expr)))

    def on_json(sample):
        m = json.loads(sample.payload.to_bytes())
        with lock:
            plain[round(m["t"] * 1e9)] = m

    subs = [
        session.declare_subscriber(cf_key, on_ros),
        session.declare_subscriber("miri/rosbench/measured_cf", on_json),
    ]
    wait_until(lambda: len(ros) >= 3100, timeout=60)
    time.sleep(0.3)  # the JSON stream's copies of the last ones
    for s in subs:
        s.undeclare()
    with lock:
        got, by_stamp = list(ros), dict(plain)
    # A new subscription's first samples may come ahead of a few it never gets (zenoh's matching
    # while the route is set up, seen in a fresh clone's run): 3,000 consecutive after the first 100.
    seqs = np.array([g[0] for g in got])[100:]
    assert np.all(np.diff(seqs) == 1), f"gaps in the attachment's sequence at {np.flatnonzero(np.diff(seqs) != 1)[:5]}"
    assert len({g[2] for g in got}) == 1, "one publisher, one GID"
    # rmw_zenoh's GID: XXH3-128 of the publisher's liveliness token, low 64 bits then high, little-endian
    tokens = [str(r.ok.key_expr) for r in session.liveliness().get("@ros2_lv/7/**", timeout=5.0)]
    (cf_token,) = [t for t in tokens if "/MP/" in t and "%measured_cf/" in t]
    assert got[0][2] == rmw_gid(cf_token)
    assert all(g[4] == cf_key for g in got)
    matched = 0
    for _, t_ns, _, msg, _ in got:
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        assert msg.header.frame_id == "B"
        assert t_ns >= stamp, "the source timestamp is the put's, after the frame arrived"
        if stamp == 0:  # an invalid reading: CRTK's zero stamp; never matched as a valid one
            continue
        j = by_stamp.get(stamp)
        if j is None:
            continue
        assert j["valid"], f"seq {j['seq']}: the JSON stream says invalid, the ROS message has a stamp"
        w = msg.wrench
        np.testing.assert_allclose([w.force.x, w.force.y, w.force.z], j["force"], rtol=0, atol=1e-12)
        np.testing.assert_allclose([w.torque.x, w.torque.y, w.torque.z], j["torque"], rtol=0, atol=1e-12)
        matched += 1
    assert matched >= 2500, f"only {matched} of {len(got)} ROS samples matched a valid JSON sample"
    forces = np.array([[g[3].wrench.force.x, g[3].wrench.force.y, g[3].wrench.force.z] for g in got])
    assert np.ptp(forces, axis=0).max() > 1.0, "the bench_ii schedule hangs loads: the forces must move"


def test_invalid_readings_go_out_with_a_zero_stamp_and_valid_ones_with_theirs():
    """In-process, readings made by the real estimator with a known validity pattern: each is
    told apart by its force (x = its seq), so the decoder checks every one it heard."""
    import zenoh

    from daq_service.reading import Reading
    from daq_service.ros2.rmw_zenoh import Ros2Node
    from daq_service.sinks.zenoh_sink import zenoh_config
    from drivers.base import Sample, Status
    from estimators import Estimator, load_mechanism

    mech = load_mechanism("mm2_bench_ii")
    estimate = Estimator(mech).update(np.zeros(mech.n_cables))
    ep = f"tcp/127.0.0.1:{free_port()}"
    service = zenoh.open(zenoh_config([ep], []))
    client = wait_until(lambda: (s := zenoh.open(zenoh_config([], [ep]))) and list(s.info.peers_zid()) and s, 20)
    node = Ros2Node(service, "arm", mech.cable_names, "tool_base", domain_id=3)
    cf: list = []
    js: list = []
    subs = [
        client.declare_subscriber(
            ros_key(3, "arm", "measured_cf", TOPICS["measured_cf"], WRENCH_HASH),
            lambda s: cf.append(
                (decode_attachment(s), STORE.deserialize_cdr(s.payload.to_bytes(), TOPICS["measured_cf"]))
            ),
        ),
        client.declare_subscriber(
            ros_key(3, "arm", "measured_js", TOPICS["measured_js"], STORE.hash_rihs01(TOPICS["measured_js"])),
            lambda s: js.append(STORE.deserialize_cdr(s.payload.to_bytes(), TOPICS["measured_js"])),
        ),
    ]

    def valid(seq: int) -> bool:
        return seq % 7 not in (3, 4)

    def reading(seq: int) -> Reading:
        t = 1.7e9 + seq * 1e-3
        sample = Sample(seq, time.monotonic(), t, seq * 1e-3, np.zeros(mech.n_cables), Status(0))
        ok = valid(seq)
        return Reading(sample, estimate, ok, "" if ok else "cable lengths disagree", np.array([seq, 0.0, 0.0]))

    try:
        seq = 0
        while not cf:  # until the subscriber is known to the publisher's session
            node.handle(reading(seq))
            seq, _ = seq + 1, time.sleep(0.01)
        first = seq
        for seq in range(first, first + 300):
            node.handle(reading(seq))
        wait_until(lambda: int(cf[-1][1].wrench.force.x) == first + 299 and len(js) >= 300, timeout=10)
    finally:
        for s in subs:
            s.undeclare()
        node.close()
        client.close()
        service.close()
    heard = [(int(m.wrench.force.x), att, m) for att, m in cf if m.wrench.force.x >= first]
    assert [h[0] for h in heard] == list(range(first, first + 300)), "every reading, in order"
    assert np.all(np.diff([att[0] for _, att, _ in heard]) == 1)
    for seq, _, m in heard:
        stamp = m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
        assert m.header.frame_id == "tool_base"
        if valid(seq):
            assert stamp == round((1.7e9 + seq * 1e-3) * 1e9), seq
        else:
            assert stamp == 0, f"seq {seq} is invalid: CRTK's zero stamp, got {stamp}"
    # Joint states: lengths in m, tensions in N; the velocity NaN next to an invalid reading, else
    # the difference of equal lengths (the same estimate each time): zero.
    by_stamp = {m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec: m for m in js}
    for seq in range(first + 1, first + 300):
        m = by_stamp.get(round((1.7e9 + seq * 1e-3) * 1e9))
        if m is None:
            assert not valid(seq)
            continue
        np.testing.assert_allclose(m.position, estimate.lengths, rtol=0, atol=1e-15)
        np.testing.assert_allclose(m.effort, estimate.tensions, rtol=0, atol=1e-12)
        if valid(seq - 1):
            np.testing.assert_array_equal(m.velocity, np.zeros(mech.n_cables))
        else:
            assert np.all(np.isnan(m.velocity)), seq


def test_liveliness_lists_the_node_its_publishers_and_the_tare_service(ros_service):
    session, _, _ = ros_service

    def tokens_now():  # the session may have joined before the node declared its entities
        got = [str(reply.ok.key_expr) for reply in session.liveliness().get("@ros2_lv/7/**", timeout=5.0)]
        return got if any("/SS/" in t for t in got) else None

    tokens = wait_until(tokens_now, timeout=30)
    nodes = [t for t in tokens if t.split("/")[5] == "NN"]
    assert len(nodes) == 1, tokens
    parts = nodes[0].split("/")
    # @ros2_lv/<domain>/<zid>/<node id>/<entity id>/NN/<enclave>/<namespace>/<node>
    assert parts[1] == "7" and parts[3] == parts[4] and parts[6:] == ["%", "%miri%rosbench", "miri_daq"]
    zid = parts[2]
    assert zid in [str(z) for z in session.info.peers_zid()], "the zid is the service's session's"
    publishers = {}
    for t in tokens:
        p = t.split("/")
        if p[5] == "MP":
            assert p[2] == zid and p[3] == parts[3], "the publisher's node is that node"
            assert p[6:9] == ["%", "%miri%rosbench", "miri_daq"]
            publishers[p[9]] = (p[10], p[11], p[12])
    assert set(publishers) == {f"%miri%rosbench%{t}" for t in TOPICS}, publishers
    for topic, type_name in TOPICS.items():
        dds_type, type_hash, qos = publishers[f"%miri%rosbench%{topic}"]
        assert dds_type == dds(type_name)
        assert type_hash == STORE.hash_rihs01(type_name)
        assert qos == "::,10:,:,:,,", qos  # ROS 2's default profile, as rmw_zenoh writes it
        # ... and as rmw_zenoh's keyexpr_to_qos reads it: 6 parts; history, deadline, lifespan and
        # liveliness with 2, 2, 2 and 3 sub-parts.
        parts = qos.split(":")
        assert len(parts) == 6 and [len(p.split(",")) for p in parts[2:]] == [2, 2, 2, 3]
        assert parts[2].split(",")[1] == "10"
    assert publishers["%miri%rosbench%measured_cf"][1] == WRENCH_HASH
    services = [t.split("/") for t in tokens if t.split("/")[5] == "SS"]
    assert [s[9:12] for s in services] == [["%miri%rosbench%tare", "std_srvs::srv::dds_::Trigger_", TRIGGER_HASH]]
    entity_ids = [t.split("/")[4] for t in tokens]
    assert len(set(entity_ids)) == len(entity_ids), "each entity its own id"


def test_operating_state_and_the_filtered_wrench():
    """A service with --lowpass: operating_state as crtk_msgs/OperatingState (ENABLED, homed, not
    busy), on change and every second; measured_cf_filtered beside the raw wrench."""
    from ..conftest import Processes

    procs = Processes()
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    try:
        svc = procs.start(
            "run", "--ros2", "--ros-domain-id", "9", "--rate", "1000", "--lowpass", "20", "--zenoh-listen", ep,
            "--no-api", "--quiet", "--device-id", "lp",
        )  # fmt: skip
        session = zenoh_session_to(ep, svc)
        states, filtered = [], []
        state_key = ros_key(
            9, "lp", "operating_state", TOPICS["operating_state"], STORE.hash_rihs01(TOPICS["operating_state"])
        )
        subs = [
            session.declare_subscriber(
                state_key,
                lambda s: states.append(STORE.deserialize_cdr(s.payload.to_bytes(), TOPICS["operating_state"])),
            ),
            session.declare_subscriber(
                ros_key(9, "lp", "measured_cf_filtered", TOPICS["measured_cf"], WRENCH_HASH),
                lambda s: filtered.append(STORE.deserialize_cdr(s.payload.to_bytes(), TOPICS["measured_cf"])),
            ),
        ]
        wait_until(lambda: len(states) >= 2 and len(filtered) >= 500, timeout=30)
        for sub in subs:
            sub.undeclare()
        session.close()
    finally:
        procs.close()
    assert all(m.state == "ENABLED" and m.is_homed and not m.is_busy for m in states), states
    assert all(m.header.stamp.sec > 0 for m in states)
    valid = [m for m in filtered if m.header.stamp.sec > 0]
    assert len(valid) >= 400, "the low-pass settles within 3 time constants (24 ms at 20 Hz)"
    assert all(abs(m.wrench.force.z) < 0.05 for m in valid), "nothing hung: the filtered force is near zero"


def _up(url: str) -> bool:
    try:
        return httpx.get(url).status_code == 200
    except httpx.ConnectError:
        return False


def _call_tare(session, seq: int, gid: bytes):
    key = f"7/miri/rosbench/tare/std_srvs::srv::dds_::Trigger_/{TRIGGER_HASH}"
    request = STORE.serialize_cdr(STORE.types["std_srvs/msg/Trigger_Request"](), "std_srvs/msg/Trigger_Request")
    att = ATTACHMENT.pack(seq, time.time_ns(), 16, gid)
    replies = list(session.get(key, payload=bytes(request), attachment=att, timeout=30.0))
    assert len(replies) == 1, replies
    reply = replies[0].ok
    r_seq, _, r_gid = (
        ATTACHMENT.unpack(reply.attachment.to_bytes())[0],
        None,
        ATTACHMENT.unpack(reply.attachment.to_bytes())[3],
    )
    assert r_seq == seq and r_gid == gid, "the reply names the request it answers"
    return STORE.deserialize_cdr(reply.payload.to_bytes(), "std_srvs/msg/Trigger_Response")


def test_the_tare_service_zeroes_the_sensor_and_refuses_under_a_load(ros_service):
    session, _, url = ros_service
    headers = {"Authorization": "Bearer t0k"}
    wait_until(lambda: _up(f"{url}/api/v1/health"), timeout=30)
    # bench_ii hangs loads in turn: hold one on, and the tare is refused with the reason
    r = httpx.post(f"{url}/api/v1/sim/load", json={"force": [0.0, 0.0, -2.0]}, headers=headers)
    assert r.status_code == 200, r.text
    refused = _call_tare(session, 1, bytes(range(16)))
    assert not refused.success and "hung" in refused.message, refused.message
    r = httpx.post(f"{url}/api/v1/sim/load", json={"force": [0.0, 0.0, 0.0]}, headers=headers)
    assert r.status_code == 200, r.text
    before = httpx.get(f"{url}/api/v1/tare").json()
    done = _call_tare(session, 2, bytes(range(16, 32)))
    assert done.success, (done.message, httpx.get(f"{url}/api/v1/health").json())
    after = httpx.get(f"{url}/api/v1/tare").json()
    assert after != before and after["source"] == "measured", (before, after)
