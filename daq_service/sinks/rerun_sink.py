"""Readings to rerun, for people at the bench. Entity paths, written down once:

    bench/B            the exit points on the fixed part (static)
    bench/A            the anchors on the mobile part, where A is now
    bench/cables       anchor-to-exit lines, coloured by tension (blue slack .. red at 2x preload)
    bench/force        the force arrow at P (2 mm per newton)
    bench/trail        P's last 300 positions
    bench/gravity      gravity's direction in B, from B's origin (1 mm per m/s^2): the base's orientation
    gravity/{x,y,z}    the gravity in B each reading was estimated under, m/s^2
    force/{x,y,z}      CF, N; and force/applied/{x,y,z}, MF, when the simulator knows it
    tip/{x,y,z}        displacement of P from the tare, mm
    tension/<cable>    N;  elongation/<cable>, mm

Scalars go in columns, batched every 0.25 s of device time, on the timelines ``seq`` and
``device_time``; the geometry at 30 Hz of device time (on a grid of 1/30 s: the same points a
second at 500 Hz as at 1 kHz or 5 kHz, whatever rate the simulator was configured for). The
recording stream is the sink's own, never rerun's global one.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from daq_service.reading import Reading
from estimators.mechanism import Mechanism
from estimators.statics import to3

GEOMETRY_HZ = 30.0
SCALAR_BATCH_S = 0.25  # each send_columns is a chunk: few, large chunks keep the SDK's memory flat
SCALAR_BATCH_MAX = 20_000  # rows: a flush even when the device's time does not move
ARROW_M_PER_N = 2e-3
GRAVITY_M_PER_M_S2 = 1e-3  # the gravity arrow: 9.8 mm long
TRAIL = 300


def blueprint() -> rrb.Blueprint:
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="bench", name="bench"),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="force", name="force (CF, MF), N"),
                rrb.TimeSeriesView(origin="tip", name="tip displacement, mm"),
                rrb.TimeSeriesView(origin="tension", name="tensions, N"),
                rrb.TimeSeriesView(origin="elongation", name="elongations, mm"),
                rrb.TimeSeriesView(origin="gravity", name="gravity in B, m/s^2"),
            ),
        ),
        collapse_panels=True,
    )


def open_recording(target: str, application_id: str = "miri-daq") -> tuple[rr.RecordingStream, str]:
    """``save:FILE``, ``spawn``, ``connect:URL`` or ``serve``; returns the stream and where it goes."""
    rec = rr.RecordingStream(application_id)
    bp = blueprint()
    if target.startswith("save:"):
        path = target[5:]
        # No footer: its index of every chunk would grow in memory with the recording's length.
        rec.save(path, default_blueprint=bp, write_footer=False)
        return rec, path
    if target == "spawn":
        rec.spawn(default_blueprint=bp)
        return rec, "a spawned viewer"
    if target.startswith("connect:"):
        rec.connect_grpc(target[8:], default_blueprint=bp)
        return rec, target[8:]
    if target == "serve":
        return rec, rec.serve_grpc(default_blueprint=bp)
    raise ValueError(f"--rerun takes save:FILE, spawn, connect:URL or serve, not {target!r}")


def _rotation(q: np.ndarray) -> np.ndarray:
    x, y, z, w = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


class RerunSink:
    name = "rerun"

    def __init__(
        self,
        rec: rr.RecordingStream,
        mech: Mechanism,
        applied_load: Callable[[], np.ndarray | None] | None = None,
        geometry_hz: float = GEOMETRY_HZ,
    ) -> None:
        """``applied_load``: the load hung at P now (N, B frame), logged beside the estimate (the simulator's)."""
        self.rec, self.mech = rec, mech
        self.cables = mech.cable_names
        self.fixed, self.mobile, self.point_p = to3(mech.fixed), to3(mech.mobile), to3(mech.point_p)
        self.preload = float(np.mean(mech.preload)) or 1.0
        self.applied_load = applied_load
        self.geometry_period_s = 1.0 / geometry_hz
        self._next_geometry = -math.inf  # device time of the next geometry point
        self._batch_start = math.nan  # device time of the first row in the batch
        self._rows: list[Reading] = []
        self._trail: deque = deque(maxlen=TRAIL)
        self.samples = 0
        self.geometry_points = 0
        rec.log(
            "bench/B",
            rr.Points3D(self.fixed, radii=0.0006, labels=list(self.cables), colors=[120, 120, 120]),
            static=True,
        )

    def handle(self, reading: Reading) -> None:
        t = reading.sample.t_device
        if not self._rows:
            self._batch_start = t
        self._rows.append(reading)
        # Decimated on the device's clock, not by counting samples: a grid of 1/geometry_hz,
        # restarted when the clock jumps back (a new epoch) or far ahead (a gap).
        if t >= self._next_geometry or t < self._next_geometry - 2 * self.geometry_period_s:
            self._geometry(reading)
            self.geometry_points += 1
            step = self.geometry_period_s
            following = self._next_geometry + step
            self._next_geometry = following if t < following <= t + step else t + step
        if not abs(t - self._batch_start) < SCALAR_BATCH_S or len(self._rows) >= SCALAR_BATCH_MAX:
            self._flush()

    def _flush(self) -> None:
        rows, self._rows = self._rows, []
        if not rows:
            return
        rec = self.rec
        seq = [r.seq for r in rows]
        times = rr.TimeColumn("device_time", duration=[r.sample.t_device for r in rows])
        index = [rr.TimeColumn("seq", sequence=seq), times]
        force = np.array([r.force for r in rows])
        tip = np.array([r.displacement for r in rows]) * 1e3
        tension = np.array([r.estimate.tensions for r in rows])
        elong = np.array([r.estimate.elongations for r in rows]) * 1e3
        for i, axis in enumerate("xyz"):
            rec.send_columns(f"force/{axis}", indexes=index, columns=rr.Scalars.columns(scalars=force[:, i]))
            rec.send_columns(f"tip/{axis}", indexes=index, columns=rr.Scalars.columns(scalars=tip[:, i]))
        gravity = np.array([r.gravity if r.gravity is not None else np.full(3, np.nan) for r in rows])
        for i, axis in enumerate("xyz"):
            rec.send_columns(f"gravity/{axis}", indexes=index, columns=rr.Scalars.columns(scalars=gravity[:, i]))
        for j, name in enumerate(self.cables):
            rec.send_columns(f"tension/{name}", indexes=index, columns=rr.Scalars.columns(scalars=tension[:, j]))
            rec.send_columns(f"elongation/{name}", indexes=index, columns=rr.Scalars.columns(scalars=elong[:, j]))
        if self.applied_load is not None and (load := self.applied_load()) is not None:
            for i, axis in enumerate("xyz"):
                rec.send_columns(
                    f"force/applied/{axis}",
                    indexes=index,
                    columns=rr.Scalars.columns(scalars=np.full(len(rows), load[i])),
                )
        self.samples += len(rows)

    def _geometry(self, r: Reading) -> None:
        rec = self.rec
        rec.set_time("seq", sequence=r.seq)
        rec.set_time("device_time", duration=r.sample.t_device)
        S = _rotation(r.estimate.orientation)
        tip = r.estimate.position
        origin = tip - S @ self.point_p
        anchors = origin + self.mobile @ S.T
        heat = np.clip(r.estimate.tensions / (2 * self.preload), 0, 1)
        colors = np.stack([255 * heat, 60 * np.ones_like(heat), 255 * (1 - heat)], -1).astype(np.uint8)
        rec.log("bench/A", rr.Points3D(anchors, radii=0.0006, colors=[40, 160, 40]))
        rec.log(
            "bench/cables",
            rr.LineStrips3D(
                np.stack([anchors, self.fixed], 1),
                colors=colors,
                radii=0.0002,
                labels=[f"{t:.2f} N" for t in r.estimate.tensions],
            ),
        )
        rec.log("bench/force", rr.Arrows3D(origins=[tip], vectors=[r.force * ARROW_M_PER_N], colors=[230, 120, 0]))
        if r.gravity is not None:
            rec.log(
                "bench/gravity",
                rr.Arrows3D(origins=[[0.0, 0.0, 0.0]], vectors=[r.gravity * GRAVITY_M_PER_M_S2], colors=[122, 79, 196]),
            )
        self._trail.append(tip)
        if len(self._trail) > 1:
            rec.log("bench/trail", rr.LineStrips3D([np.array(self._trail)], radii=0.0001, colors=[200, 200, 0]))

    def close(self) -> None:
        self._flush()
        self.rec.flush()
        self.rec.disconnect()
