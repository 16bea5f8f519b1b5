"""The ROS 2 messages: type hashes against known answers, and the loop's fast encoder against
messages built anew, byte for byte."""

from __future__ import annotations

import time

import numpy as np
from rosbags.typesys import Stores, get_typestore

from daq_service.reading import Reading
from daq_service.ros2.interfaces import dds_name, msgdef, serialize, type_hash
from daq_service.ros2.messages import CdrEncoder, RosEncoder
from drivers.base import Sample, Status
from estimators import Estimator, load_mechanism

JAZZY = get_typestore(Stores.ROS2_JAZZY)


def test_type_hashes_are_ros_2s():
    # Known answers from ROS 2 Jazzy (a WrenchStamped key of rmw_zenoh, a Trigger service key).
    assert type_hash("geometry_msgs/msg/WrenchStamped") == (
        "RIHS01_8dc3deaf06b2ab281f9f9a742a8961c328ca7cec16e3fd6586d3a5c83fa78f77"
    )
    assert type_hash("std_srvs/srv/Trigger") == (
        "RIHS01_eeff2cd6fa5ad9d27cdf4dec64818317839b62f212a91e6b5304b634b2062c5f"
    )
    for name in ("geometry_msgs/msg/PoseStamped", "sensor_msgs/msg/JointState", "std_msgs/msg/Header"):
        assert type_hash(name) == JAZZY.hash_rihs01(name)
    assert dds_name("crtk_msgs/msg/OperatingState") == "crtk_msgs::msg::dds_::OperatingState_"
    assert "bool is_busy" in msgdef("crtk_msgs/msg/OperatingState")
    assert "MSG: std_msgs/Header" in msgdef("geometry_msgs/msg/WrenchStamped")


def test_the_fast_encoder_writes_the_same_bytes_as_messages_built_anew():
    mech = load_mechanism("mm2_bench_ii")
    est = Estimator(mech)
    slow, fast = RosEncoder("base", mech.cable_names), CdrEncoder("base", mech.cable_names)
    rng = np.random.default_rng(1)
    for seq in range(300):
        sample = Sample(seq, time.monotonic(), 1.7e9 + seq * 1e-3, seq * 1e-3, np.zeros(8), Status(0))
        e = est.update(rng.normal(0, 1e-4, mech.n_cables))
        r = Reading(sample, e, seq % 9 not in (4, 5), "")
        assert bytes(fast.wrench(r)) == serialize(slow.wrench(r))
        assert bytes(fast.pose(r)) == serialize(slow.pose(r))
        js = bytes(fast.joint_state(r))
        assert js == serialize(slow.joint_state(r))
        decoded = JAZZY.deserialize_cdr(js, "sensor_msgs/msg/JointState")
        np.testing.assert_array_equal(decoded.effort, e.tensions)
        assert (decoded.header.stamp.sec == 0) == (not r.valid)
