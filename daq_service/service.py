"""Assembles a running acquisition from Settings: driver, estimator, pipeline, zenoh, status line."""

from __future__ import annotations

import gc
import logging
import os
import secrets
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import zenoh

from daq_service.bench.controller import BenchController
from daq_service.bench.jobs import Jobs
from daq_service.gravity.sources import ArmPose, DriverGravity, FixedGravity, check_rotation
from daq_service.pipeline import OperatingState, Pipeline
from daq_service.settings import Settings
from daq_service.sinks.base import InlineRunner, SinkRunner
from daq_service.sinks.filters import Limits, LowPass
from daq_service.sinks.zenoh_sink import ZenohSink, ZenohStartError, open_session, zenoh_config
from daq_service.status import StatusLine
from drivers.base import ChannelScale, Driver
from drivers.registry import create_driver
from estimators.estimator import Estimator, per_cable
from estimators.mechanism import Mechanism, load_mechanism

if TYPE_CHECKING:
    from daq_service.actuation.controller import Actuator
    from daq_service.actuation.crtk import CrtkCommands, Dispatch
    from daq_service.actuation.drives import Drives
    from daq_service.recording.process import RecorderProcess
    from daq_service.ros2.rmw_zenoh import Ros2Node
    from daq_service.sinks.rerun_sink import RerunSink
    from drivers.can.channels import ChannelConfig
    from drivers.can.driver import CanDriver
    from simulated_hw.bench import SimulatedBench
    from simulated_hw.can_device import VirtualCanDevice
    from simulated_hw.canopen_drives import CanopenDriveSimulator

log = logging.getLogger(__name__)

SWITCH_INTERVAL_S = 5e-4


def build_driver(settings: Settings, mech: Mechanism) -> Driver:
    d = settings.driver
    if d.type == "sim":
        return create_driver(
            "sim",
            mechanism=mech,
            rate_hz=settings.rate_hz,
            schedule=d.schedule,
            noise_m=d.noise_m,
            damping_n_s_per_m=d.damping_n_s_per_m,
            ramp_s=d.ramp_s,
            stiffness_scale=d.stiffness_scale,
            mass_scale=d.mass_scale,
            com_offset_m=None if d.com_offset_mm is None else np.asarray(d.com_offset_mm) * 1e-3,
            orientations=d.orientations,
            orientation_hold_s=d.orientation_hold_s,
        )
    if d.type == "replay" and str(d.port).lower().endswith(".mcap"):
        return create_driver("mcap_replay", path=d.port, channel_names=mech.cable_names)
    if d.type == "replay":
        return create_driver("replay", path=d.port, channel_names=mech.cable_names, channels=settings.channel or None)
    if d.type == "can":
        return create_driver(
            "can",
            bus=d.bus,
            channel_names=mech.cable_names,
            channels=can_channels(settings, mech),
            stuck_after=d.stuck_after,
        )
    if not d.port:
        raise ValueError("driver.type is 'serial' but no port is given (--serial PORT)")
    scales = [ChannelScale(d.scale_m_per_count)] * mech.n_cables
    return create_driver("serial", port=d.port, channel_names=mech.cable_names, scales=scales, baudrate=d.baudrate)


def declared_noise(settings: Settings, mech: Mechanism) -> tuple[np.ndarray, np.ndarray]:
    """Each channel's declared noise and resolution (m): the noise from settings, the resolution
    from the driver's scale (one count)."""
    d, n = settings.driver, mech.n_cables
    noise = per_cable(np.asarray(d.sensor_noise_m, float), "driver.sensor_noise_m", mech)
    if d.type == "serial":
        resolution = np.full(n, d.scale_m_per_count)
    elif d.type in ("can", "replay"):
        from drivers.can.channels import default_channels

        by_cable = {c.cable: c for c in settings.channel or default_channels(mech.cable_names)}
        resolution = np.array([by_cable[c].m_per_count if c in by_cable else 1e-7 for c in mech.cable_names])
    else:
        from drivers.base import ChannelScale

        resolution = np.full(n, ChannelScale().scale)  # the simulated bench's sensors
    return noise, resolution


def can_channels(settings: Settings, mech: Mechanism) -> list[ChannelConfig]:
    """The CAN channels, stuck detection following the declared noise: a spring sensor quieter than
    one count repeats its count at rest as a matter of course, so it is never judged stuck unless
    its channel asks to be (``stuck_after``)."""
    from drivers.can.channels import default_channels

    channels = list(settings.channel) or default_channels(mech.cable_names)
    noise, _ = declared_noise(settings, mech)
    by_cable = dict(zip(mech.cable_names, noise, strict=True))
    return [
        c.model_copy(update={"stuck_after": 0})
        if c.kind == "spring" and c.stuck_after is None and by_cable.get(c.cable, 0.0) < c.m_per_count
        else c
        for c in channels
    ]


def simulated_can_device(settings: Settings, mech: Mechanism, driver: CanDriver) -> VirtualCanDevice:
    """The simulated bench on python-can's virtual bus, beside the driver, in this process."""
    from simulated_hw.bench import SimulatedBench
    from simulated_hw.can_device import CanFrameSource, VirtualCanDevice
    from simulated_hw.schedule import make_schedule

    d = settings.driver
    if d.bus.get("interface") != "virtual":
        raise ValueError("driver.simulate needs driver.bus.interface = 'virtual' (the simulator's bus)")
    bench = SimulatedBench(
        mech,
        make_schedule(d.schedule, mech.planar, d.ramp_s),
        settings.rate_hz,
        d.noise_m,
        damping_n_s_per_m=d.damping_n_s_per_m,
    )
    return VirtualCanDevice(CanFrameSource(bench, driver.channels, fd=driver.fd), d.bus.get("channel", "miri"))


def gravity_source_name(settings: Settings) -> str:
    """Where the base's orientation comes from: ``gravity.source``, with 'auto' the driver's for the
    simulator and an MCAP replay (each sample carries its gravity), else the fixed one."""
    source = settings.gravity.source
    if source != "auto":
        return source
    d = settings.driver
    return "driver" if d.type == "sim" or (d.type == "replay" and str(d.port).lower().endswith(".mcap")) else "fixed"


def _env_config() -> Path | None:
    """The zenoh configuration file named by ZENOH_CONFIG, zenoh's own convention."""
    path = os.environ.get("ZENOH_CONFIG")
    return Path(path) if path else None


def _ros_domain_id() -> int:
    """ROS 2's own convention: ROS_DOMAIN_ID, 0 when unset."""
    value = os.environ.get("ROS_DOMAIN_ID", "").strip()
    if not value:
        return 0
    if not (value.isascii() and value.isdigit()) or int(value) > 232:
        raise ValueError(f"ROS_DOMAIN_ID={value!r}: give a domain from 0 to 232, or unset it (domain 0)")
    return int(value)


def _per_axis(limit: list[float] | None) -> tuple[float, float, float]:
    """A limit per axis as settings give it (three values, or none: no limit)."""
    x, y, z = limit or (float("inf"),) * 3  # settings validate three
    return x, y, z


class Service:
    """Everything that runs while the service runs; started and stopped as one."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        # Refused before anything opens (a session's threads would keep the process up).
        self.ros_domain_id = (
            (settings.ros2.domain_id if settings.ros2.domain_id is not None else _ros_domain_id())
            if settings.ros2.enabled
            else None
        )
        if settings.ros2.enabled and not settings.zenoh.enabled:
            raise ValueError("ros2 (--ros2) needs zenoh: rmw_zenoh is zenoh; drop --no-zenoh (zenoh.enabled = false)")
        self.gravity_source = gravity_source_name(settings)
        if self.gravity_source == "arm" and not settings.zenoh.enabled:
            raise ValueError("gravity from an arm's pose (--arm-pose) needs zenoh: drop --no-zenoh")
        arm_mount = check_rotation(settings.gravity.mount_rotation, "gravity.mount_rotation")
        arm_world = check_rotation(settings.gravity.world_rotation, "gravity.world_rotation")
        if settings.driver.orientations and settings.driver.type != "sim":
            raise ValueError("driver.orientations (--sim-orientations) turns the simulated bench: use it with --sim")
        self.mechanism = load_mechanism(settings.mechanism)
        noise, resolution = declared_noise(settings, self.mechanism)
        if self.mechanism.motors is not None:  # a cable's length is its winding too: its encoder's count adds
            from daq_service.actuation.drives import winding_resolution_m
            from simulated_hw.motors import COUNTS_PER_REV

            resolution = np.hypot(resolution, winding_resolution_m(self.mechanism, COUNTS_PER_REV))
        self.estimator = Estimator(
            self.mechanism,
            settings.model,
            noise,
            resolution,
            settings.validity.config(),
            np.asarray(settings.driver.stiffness_uncertainty, float),
        )
        self.session: zenoh.Session | None = None
        self.ros2_node: Ros2Node | None = None
        self.zenoh_config_file: Path | None = None
        self.status: StatusLine | None = None
        self.running = False
        self._switch_interval_before = sys.getswitchinterval()
        driver = build_driver(settings, self.mechanism)
        fixed = FixedGravity(self.estimator.ref.gravity)  # 3 numbers, a planar mechanism's too
        self.pipeline = Pipeline(
            driver, self.estimator, gravity=DriverGravity(fixed) if self.gravity_source == "driver" else fixed
        )
        # The actuated mode: a mechanism with motors, their drives, and the controller the loop steps.
        self._event_sinks: list[Callable[[dict[str, Any]], None]] = []
        self.drive_sim: CanopenDriveSimulator | None = None  # the simulator's drives as CANopen nodes
        self.actuator: Actuator | None = self._actuator(settings) if self.mechanism.motors is not None else None
        self.pipeline.actuator = self.actuator
        self.crtk: CrtkCommands | None = None
        self.dispatch: Dispatch | None = None  # commands from zenoh's keys and ROS 2's topics, to the actuator
        if settings.actuation.accept_commands and self.actuator is None:
            raise ValueError(
                f"actuation.accept_commands (--accept-commands): mechanism {self.mechanism.name!r} has no motors; "
                "give one with a [cable.motor] on every cable (for example --mechanism mm2_bench_ii_motors)"
            )
        if settings.actuation.accept_commands and not settings.zenoh.enabled:
            raise ValueError("actuation.accept_commands (--accept-commands) takes commands on zenoh: drop --no-zenoh")
        if settings.limits.force_n or settings.limits.torque_nm:
            self.pipeline.limits = Limits(_per_axis(settings.limits.force_n), _per_axis(settings.limits.torque_nm))
        self.bench = BenchController(
            settings.data_dir,
            settings.device_id,
            self.pipeline,
            self.sim_bench,
            # The tare's loaded check takes one relative uncertainty for every force axis: with one
            # per cable, the largest (a list here broke that check with a shape mismatch).
            float(np.max(settings.driver.stiffness_uncertainty)),
            gravity_by_hand=self.gravity_source != "arm",
        )
        self.jobs = Jobs()  # averages too long for a request (REST answers 202 with the job's URL)
        self.rerun_sink: RerunSink | None = None
        if settings.rerun:
            self._add_rerun(settings.rerun)
        self.token = settings.token or secrets.token_urlsafe(16)
        self.token_generated = settings.token is None
        self.recorder: RecorderProcess | None = None
        if settings.record.experiments:
            self.bench.recorder_for = self._recorder  # each experiment run's run.mcap
        if settings.record.path is not None:
            try:
                self._add_recorder()
            except BaseException:
                self.bench.close()
                raise
        self.can_device: VirtualCanDevice | None = None
        if settings.driver.type == "can" and settings.driver.simulate:
            from drivers.can.driver import CanDriver

            assert isinstance(driver, CanDriver)  # build_driver made it so for driver.type "can"
            self.can_device = simulated_can_device(settings, self.mechanism, driver)
        # zenoh last: whatever can refuse the start above (the device's folder held, a rerun target, the
        # CAN simulator's bus) does so before a session exists whose threads would keep the process up.
        if settings.zenoh.enabled:
            z = settings.zenoh
            self.zenoh_config_file = z.config_file or _env_config()
            try:
                self.session = open_session(zenoh_config(z.listen, z.connect, self.zenoh_config_file, z.mode))
            except ZenohStartError:
                self.bench.close()  # the device's folder is free again for a start done right
                if self.recorder is not None:
                    self.recorder.close()
                raise
            # At each sample's own time step: its cut-off holds at the device's rate, whatever rate_hz says.
            lowpass = LowPass(z.lowpass_hz) if z.lowpass_hz else None
            zsink = ZenohSink(
                self.session,
                settings.device_id,
                self.mechanism.cable_names,
                z.encoding,
                lowpass,
                self._state,
                snapshot=self.pipeline.snapshot,
                actuator=self.actuator,
            )
            # In the loop: a put only queues, and a thread would cost more than it.
            self.pipeline.sinks.append(InlineRunner(zsink))
            self._event_sinks.append(zsink.event)
            if self.actuator is not None and settings.actuation.accept_commands:
                from daq_service.actuation.crtk import CrtkCommands, Dispatch

                self.dispatch = Dispatch(self.actuator)
                self.crtk = CrtkCommands(self.session, settings.device_id, self.dispatch)
            if self.ros_domain_id is not None:
                self._add_ros2(self.ros_domain_id)
                if self.dispatch is not None and self.ros2_node is not None:  # the same commands, as ROS 2 topics
                    from daq_service.ros2.commands import Ros2Commands

                    Ros2Commands(self.ros2_node, self.dispatch, self.mechanism.frame_id, self.mechanism.cable_names)
            if self.gravity_source == "arm":
                g = settings.gravity
                assert g.arm_key is not None  # the settings refuse an arm without its key
                try:
                    self.pipeline.gravity = ArmPose(
                        self.session, g.arm_key, g.max_age_s, arm_mount, arm_world, g.clock, fixed.gravity
                    )
                except zenoh.ZError as exc:  # a key expression zenoh refuses
                    self.session.close()
                    self.bench.close()
                    if self.recorder is not None:
                        self.recorder.close()
                    raise ValueError(f"gravity.arm_key {g.arm_key!r}: not a zenoh key expression ({exc})") from None

    def _add_recorder(self) -> None:
        from daq_service.recording.recorder import check_record_path, rotated_path

        r = self.settings.record
        assert r.path is not None
        rotating = bool(r.rotate_mb or r.rotate_s)
        check_record_path(rotated_path(r.path, 1) if rotating else r.path)  # one line, before the child starts
        if rotating and (taken := sorted(r.path.parent.glob(f"{r.path.stem}-[0-9][0-9][0-9][0-9]{r.path.suffix}"))):
            raise ValueError(
                f"record path {r.path}: {taken[0].name} exists, and a rotation would come to it: give another "
                "name, or move the old files away"
            )
        self.recorder = self._recorder(r.path, round(r.rotate_mb * 1e6) if r.rotate_mb else None, r.rotate_s)
        self.pipeline.sinks.append(InlineRunner(self.recorder))

    def _recorder(self, path: Path, rotate_bytes: int | None = None, rotate_s: float | None = None) -> RecorderProcess:
        """A recorder of this service's readings into ``path`` (MCAP), in a process of its own: the
        file's writing never takes the loop's interpreter lock; the loop packs each reading into a
        row, and a slow disk drops (counted), never waits."""
        from daq_service import __version__
        from daq_service.recording.process import RecorderProcess
        from daq_service.recording.recorder import mechanism_source

        s = self.settings
        name, text = mechanism_source(s.mechanism)
        init = {
            "path": str(path),
            "rotate_bytes": rotate_bytes,
            "rotate_s": rotate_s,
            "context": {
                "device_id": s.device_id,
                "mechanism_file": name,
                "mechanism_text": text,
                "settings": s.model_dump(mode="json", exclude={"token"}),
                "software_version": __version__,
                "model_offsets": self.pipeline.model_offsets.tolist(),
            },
        }
        return RecorderProcess(
            init,
            self.mechanism.n_cables,
            self._state,
            lambda: self.bench.tare.as_dict(),  # noqa: PLW0108 - the tare in use when asked, not now
            lambda: active.as_dict() if (active := self.bench.active()) is not None else None,
        )

    def _add_ros2(self, domain: int) -> None:
        from daq_service.ros2.rmw_zenoh import Ros2Node

        assert self.session is not None  # after zenoh's
        s = self.settings
        self.ros2_node = Ros2Node(
            self.session,
            s.device_id,
            self.mechanism.cable_names,
            self.mechanism.frame_id,
            domain,
            LowPass(s.zenoh.lowpass_hz) if s.zenoh.lowpass_hz else None,
            self._state,
            self._ros2_tare if s.ros2.tare_service else None,
        )
        self.pipeline.sinks.append(InlineRunner(self.ros2_node))  # in the loop, as the JSON publisher

    def _ros2_tare(self) -> str:
        """The ROS 2 tare service's tare: what REST's POST /api/v1/tare does with its defaults."""
        tare = self.bench.take_tare()
        return f"tared: {tare.samples} samples, offsets {[round(x * 1e3, 4) for x in tare.offsets_m]} mm"

    @property
    def sim_bench(self) -> SimulatedBench | None:
        """The simulated bench behind the driver, or None on hardware."""
        return getattr(self.pipeline.driver, "bench", None)

    def _add_rerun(self, target: str) -> None:
        from daq_service.sinks.rerun_sink import RerunSink, open_recording

        rec, where = open_recording(target)
        bench = self.sim_bench
        applied = (lambda: bench.load_at(bench.seq / bench.rate_hz)) if bench is not None else None
        sink = RerunSink(rec, self.mechanism, applied)  # decimated on device time, at any rate
        self.rerun_sink = sink
        self.pipeline.sinks.append(SinkRunner(sink, capacity=20_000))
        print(f"rerun: {where}", file=sys.stderr)

    def _state(self) -> dict[str, Any]:
        """CRTK's operating state: the acquisition's for a sensor (homed, never busy); with motors,
        theirs (DISABLED until enabled), the acquisition's FAULT first, and is_homed, is_busy."""
        p, a = self.pipeline, self.actuator
        if a is None:
            return {"state": p.state.value, "fault": p.fault, "is_homed": True, "is_busy": False}
        if p.state is not OperatingState.ENABLED:
            return {"state": p.state.value, "fault": p.fault, "is_homed": a.homed, "is_busy": False}
        return {"state": a.state.value, "fault": a.fault, "is_homed": a.homed, "is_busy": a.busy}

    def _actuator(self, settings: Settings) -> Actuator:
        from daq_service.actuation.controller import Actuator, Safety

        if settings.model != "exact":
            raise ValueError(
                f"mechanism {self.mechanism.name!r} has motors: the paper's model (eq. 5) is linear about the "
                "reference's pose and cannot follow them; run it with the exact model (--model exact)"
            )
        a = settings.actuation
        safety = Safety(watchdog_s=a.watchdog_s, move_speed_m_s=a.move_speed_m_s)
        return Actuator(self.mechanism, self._drives(settings), safety, on_event=self._actuation_event)

    def _drives(self, settings: Settings) -> Drives:
        """The motors' drives the settings say: the simulator's in this process, or CiA 402 drives
        on CANopen (hardware's, or the simulator's served as nodes)."""
        from daq_service.actuation.drives import SimulatedDrives

        a, mech = settings.actuation, self.mechanism
        bench = self.sim_bench
        if a.drives != "canopen" and (bench is None or bench.motors is None):
            raise ValueError(
                f"actuation.drives {a.drives!r}: the simulator's drives need the simulated bench (--sim); "
                "for drives on a CAN bus give actuation.drives = 'canopen' and actuation.canopen_bus"
            )
        if a.drives == "sim":
            assert bench is not None and bench.motors is not None
            return SimulatedDrives(bench.motors)
        from drivers.canopen.cia402 import CanopenDrives

        ids = a.node_ids or list(range(1, mech.n_cables + 1))
        if len(ids) != mech.n_cables:
            raise ValueError(
                f"actuation.node_ids {ids}: {len(ids)} ids for {mech.n_cables} cables; give one per cable, in "
                f"cable order ({', '.join(mech.cable_names)})"
            )
        bus: dict[str, Any] = dict(a.canopen_bus)
        if a.drives != "canopen":
            from simulated_hw.canopen_drives import CanopenDriveSimulator

            assert bench is not None and bench.motors is not None
            self.drive_sim = CanopenDriveSimulator(
                bench.motors, ids, channel=f"miri-drives-{os.getpid()}", socketcand=a.drives == "sim-socketcand"
            )
            bus = self.drive_sim.bus_config
        elif not bus:
            raise ValueError(
                "actuation.drives 'canopen' needs actuation.canopen_bus: the CAN bus as can.Bus takes it, for "
                'example {interface = "socketcan", channel = "can0"} or {interface = "socketcand", host = '
                '"192.168.1.10", port = 29536, channel = "can0"}'
            )
        try:
            return CanopenDrives(bus, ids, sync_period_s=a.sync_period_s, heartbeat_timeout_s=a.heartbeat_timeout_s)
        except BaseException:
            if self.drive_sim is not None:
                self.drive_sim.close()
            raise

    def _actuation_event(self, event: dict[str, Any]) -> None:
        for publish in self._event_sinks:
            publish(event)

    def start(self) -> None:
        """Start acquisition; calling it again while running does nothing."""
        if self.running:
            return
        self.running = True
        # What start-up made (the libraries, the mechanism, the app: about 200,000 objects) lives as
        # long as the process. Frozen, the garbage collector's full passes skip it: unfrozen, each
        # pass took 90 ms, which at 7 kHz is 630 samples late at once.
        # Both undone at stop (a service run in a process that goes on: the API's tests, an embedding).
        gc.freeze()
        # A thread that wants the interpreter's lock (the loop, back from a zenoh put or a read)
        # gets it within 0.5 ms of asking, not Python's default 5 ms: measured at 7 kHz, the
        # latency's maximum 9.9 -> 5.5 ms, the lowest second's rate 6,895 -> 6,983 Hz.
        self._switch_interval_before = sys.getswitchinterval()
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        self.pipeline.start()
        if self.can_device is not None:
            self.can_device.start()
        if self.settings.status_line:
            self.status = StatusLine(self.pipeline)
            self.status.start()

    def stop(self, summary: bool = True) -> None:
        """Stop everything; calling it again does nothing. ``summary``: print the counters' line."""
        if not self.running:
            return
        self.running = False
        self.bench.experiments.interrupt("the service stopped")  # a run under way ends with its files
        if self.can_device is not None:
            self.can_device.close()
        if self.status is not None:
            self.status.stop()
        self.pipeline.stop()
        if self.recorder is not None:
            self.recorder.close()  # its file finished (the pipeline's close of it waits 2 s at most)
        sys.setswitchinterval(self._switch_interval_before)
        gc.unfreeze()  # what start froze can be collected again
        if self.crtk is not None:
            self.crtk.close()
        if self.dispatch is not None:
            self.dispatch.close()
        if self.actuator is not None:
            self.actuator.drives.close()  # disabled by the pipeline's stop: the transport let go
        if self.drive_sim is not None:
            self.drive_sim.close()
        if self.session is not None:
            self.session.close()
            self.session = None
        self.bench.close()
        if not summary:
            return
        c = self.pipeline.health()["counters"]
        print(
            f"stopped: {c['samples']} samples, {c['invalid_estimates']} invalid estimates, "
            f"{c['bad_frames']} bad frames, {c['gaps']} gaps (samples missing by sequence number)"
            + (f", {c['unknown_gravity']} invalid for want of the base's orientation" if c["unknown_gravity"] else ""),
            file=sys.stderr,
        )
        if (rec := self.recorder) is not None:
            files = str(rec.files[0]) if len(rec.files) == 1 else f"{len(rec.files)} files, {rec.files[0]} ..."
            if rec.failed:
                print(
                    f"recorded: the recording stopped early ({rec.failed}): {rec.handed_over} samples handed over "
                    f"to it, {rec.dropped} dropped since; {files} reads up to its last complete chunk",
                    file=sys.stderr,
                )
            else:
                dropped = rec.dropped
                print(f"recorded: {rec.samples} samples in {files}; {dropped} dropped by the recorder", file=sys.stderr)
