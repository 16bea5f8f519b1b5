"""--ros2's settings: the domain from the flag, ROS_DOMAIN_ID or 0, and one-line refusals."""

from __future__ import annotations

import os
import subprocess
import tomllib
from pathlib import Path

import pytest

from daq_service.service import _ros_domain_id
from estimators.mechanism import MechanismError, load_mechanism, parse_mechanism

from ..conftest import daq_command


def test_the_domain_follows_ros_domain_id(monkeypatch):
    monkeypatch.delenv("ROS_DOMAIN_ID", raising=False)
    assert _ros_domain_id() == 0
    monkeypatch.setenv("ROS_DOMAIN_ID", "42")
    assert _ros_domain_id() == 42
    monkeypatch.setenv("ROS_DOMAIN_ID", "300")
    with pytest.raises(ValueError, match="ROS_DOMAIN_ID='300': give a domain from 0 to 232"):
        _ros_domain_id()


@pytest.mark.parametrize(
    ("args", "env", "says"),
    [
        (["--ros2", "--no-zenoh"], {}, "needs zenoh"),
        (["--ros-domain-id", "3"], {}, "--ros-domain-id goes with --ros2"),
        (["--ros2", "--ros-domain-id", "999"], {}, "ros2.domain_id"),
        (["--ros2"], {"ROS_DOMAIN_ID": "x"}, "ROS_DOMAIN_ID='x'"),
    ],
)
def test_bad_ros2_settings_are_one_line(args, env, says, tmp_path):
    r = subprocess.run(
        daq_command("run", *args, "--no-api", "--quiet", "--duration", "1", "--zenoh-listen", "tcp/127.0.0.1:0"),
        check=False,
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, **env},
    )
    assert r.returncode == 2, r.stderr
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and says in lines[0], r.stderr
    assert "Traceback" not in r.stderr


def test_frame_id_from_the_mechanism_file():
    doc = tomllib.loads(Path(load_mechanism("mm2_bench_ii").source).read_text())
    assert parse_mechanism(doc).frame_id == "B"
    assert parse_mechanism({**doc, "frame_id": "psm1_tool_base"}).frame_id == "psm1_tool_base"
    with pytest.raises(MechanismError, match="frame_id"):
        parse_mechanism({**doc, "frame_id": "tool base"})
