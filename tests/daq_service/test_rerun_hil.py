"""The bench in rerun: the .rrd read back with rerun's own reader."""

from __future__ import annotations

import re
import subprocess
from collections import Counter

import numpy as np
import pytest
import rerun.chunk as rc

from ..conftest import daq_command

pytestmark = pytest.mark.hil


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # written so on purpose: see the sink
def test_the_recording_holds_every_sample_and_the_3d_bench(tmp_path):
    rrd = tmp_path / "bench.rrd"
    p = subprocess.run(
        daq_command(
            "run",
            "--schedule",
            "bench_ii",
            "--rate",
            "1000",
            "--duration",
            "4",
            "--no-api",
            "--no-zenoh",
            "--quiet",
            "--rerun",
            f"save:{rrd}",
            "--sim-orientations",
            "0,x:90",
            "--sim-orientation-hold",
            "1",
        ),
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert p.returncode == 0, p.stderr
    samples = int(re.search(r"stopped: (\d+) samples", p.stderr).group(1))
    assert samples > 3900 and f"rerun: {rrd}" in p.stderr
    rows = Counter()
    for chunk in rc.RrdReader(rrd).stream():
        rows[chunk.entity_path] += chunk.num_rows
    for path in (
        "/force/x",
        "/force/y",
        "/force/z",
        "/tip/z",
        "/tension/upper_000",
        "/elongation/lower_315",
        "/force/applied/z",
        "/gravity/y",
    ):
        assert rows[path] == samples, path  # every sample of the 1 kHz series
    # The base turns between upright and on its side each second: gravity in B follows, sample by sample.
    gravity_y = np.concatenate(
        [
            c.to_record_batch().column("Scalars:scalars").to_numpy(zero_copy_only=False)
            for c in rc.RrdReader(rrd).stream()
            if c.entity_path == "/gravity/y"
        ]
    )
    assert set(np.round(np.concatenate(gravity_y).astype(float), 3)) == {0.0, -9.807}
    for path in ("/bench/A", "/bench/cables", "/bench/force", "/bench/trail", "/bench/gravity"):
        assert 3 * 25 < rows[path] < 4 * 40, path  # geometry at about 30 Hz
    assert rows["/bench/B"] == 1  # static
    assert len(rc.RrdReader(rrd).blueprints()) == 1  # with its default blueprint


def test_a_bad_rerun_target_is_a_clear_error():
    p = subprocess.run(
        daq_command("run", "--no-api", "--no-zenoh", "--duration", "1", "--rerun", "tape:deck"),
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert p.returncode == 2 and "--rerun takes save:FILE, spawn, connect:URL or serve" in p.stderr
