"""Atomic writes: a kill at any moment leaves the last good version; a corrupt file falls back."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np

from daq_service.store import read_json, write_json

WRITER = """
import sys
from daq_service.store import write_json
path, i = sys.argv[1], int(sys.argv[2])
while True:
    write_json(path, {"version": i, "payload": [i] * 2000})
    i += 1
"""


def test_a_kill_during_writes_leaves_a_readable_last_version(tmp_path):
    path = tmp_path / "calibration.json"
    rng = np.random.default_rng(0)
    last = -1
    for _ in range(15):
        p = subprocess.Popen([sys.executable, "-c", WRITER, str(path), str(last + 1)])
        time.sleep(float(rng.uniform(0.05, 0.3)))
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
        doc, warning = read_json(path)
        assert warning == "" and doc is not None
        assert doc["payload"] == [doc["version"]] * 2000  # whole, never half-written
        # Never older than the last version read: at worst the one just before the interrupted write.
        assert doc["version"] >= last
        last = doc["version"]
    assert last > 15


def test_a_corrupt_file_is_reported_and_the_previous_version_used(tmp_path):
    path = tmp_path / "tare.json"
    write_json(path, {"v": 1})
    write_json(path, {"v": 2})
    # By construction: the second write moved {"v": 1} to .prev; the corrupt text replaced {"v": 2}.
    assert json.loads((tmp_path / "tare.json.prev").read_text()) == {"v": 1}
    path.write_text('{"v": 3, "trunc')
    doc, warning = read_json(path)
    assert doc == {"v": 1}
    assert "tare.json is corrupt" in warning and "last good version" in warning
    assert read_json(tmp_path / "missing.json") == (None, "")
