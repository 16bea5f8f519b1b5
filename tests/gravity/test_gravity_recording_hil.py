"""A recording of a bench that turns, is tared on its side and has A's mass calibrated replays to
the same forces: each raw sample carries the gravity it was estimated under, and each tare the
estimator's reference (its gravity, A's mass and centre of mass)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from daq_service.recording.replay import replayer
from daq_service.service import Service
from daq_service.settings import load_settings
from daq_service.sinks.base import InlineRunner
from drivers.mcap_replay import raw_samples

pytestmark = pytest.mark.hil


class Keep:
    """Every live reading's force, by seq."""

    name = "keep"

    def __init__(self) -> None:
        self.force: dict[int, np.ndarray] = {}

    def handle(self, reading) -> None:
        self.force[reading.seq] = reading.force.copy()

    def close(self) -> None:
        pass


def test_a_turned_tared_mass_calibrated_recording_replays_exactly(tmp_path):
    path = tmp_path / "turned.mcap"
    settings = load_settings(
        None,
        data_dir=tmp_path / "data",
        status_line=False,
        api={"enabled": False},
        zenoh={"enabled": False},
        driver={"type": "sim", "schedule": "none", "mass_scale": 1.2},
        record={"path": path},
    )
    service = Service(settings)
    keep = Keep()
    service.pipeline.sinks.insert(0, InlineRunner(keep))
    service.start()
    bench = service.bench
    try:
        service.pipeline.collect(200, 5.0)
        bench.set_gravity(None, Rotation.from_euler("x", 90, degrees=True).as_quat().tolist())
        service.pipeline.collect(50, 5.0)
        tare = bench.take_tare(300)  # on its side
        assert tare.gravity is not None and abs(tare.gravity[1] + 9.80665) < 1e-9
        session = bench.new_mass_session()
        for euler in (("x", 90), ("y", 90), ("y", -90), ("x", -90)):
            bench.set_gravity(None, Rotation.from_euler(*euler, degrees=True).as_quat().tolist())
            service.pipeline.collect(50, 5.0)
            bench.add_mass_point(session.id, 300)
        fit = bench.fit_mass(session.id)
        assert abs(fit.mass_kg - 0.024) < 0.00024
        bench.apply_mass(session.id)
        bench.set_gravity(None, Rotation.from_euler("xy", [30, 40], degrees=True).as_quat().tolist())
        service.pipeline.collect(300, 5.0)
    finally:
        service.stop(summary=False)

    gravities = {tuple(np.round(s.gravity, 6)) for s in raw_samples(path) if s.gravity is not None}
    assert len(gravities) >= 5  # upright, the four poses, the last
    replayed = {r.seq: r.force for r in replayer(path).readings()}
    common = sorted(set(replayed) & set(keep.force))
    assert len(common) >= 0.99 * len(keep.force)
    worst = max(float(np.max(np.abs(replayed[s] - keep.force[s]))) for s in common)
    assert worst < 1e-9, worst
    # The last pose's unloaded readings, replayed, are near zero because the recording says how: the
    # tare's gravity and A's calibrated body (with the file's body they read A's weight error).
    last = common[-100:]
    assert np.linalg.norm(np.mean([replayed[s] for s in last], axis=0)) < 0.005
