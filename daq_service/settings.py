"""One Settings object. Precedence: command-line flags > environment (DAQ_*) > TOML file > defaults.

Nested keys in the environment use a double underscore: ``DAQ_API__PORT=8001``.
"""

from __future__ import annotations

import contextvars
from pathlib import Path
from typing import Annotated, Any, Literal

import platformdirs
from pydantic import BaseModel, ConfigDict, Field, model_validator
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict, TomlConfigSettingsSource

from drivers.can.channels import ChannelConfig
from estimators.validity import ValidityConfig

_toml_file: contextvars.ContextVar[Path | None] = contextvars.ContextVar("toml_file", default=None)


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)  # NaN passes every bound


Metres = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Relative = Annotated[float, Field(ge=0, lt=1, allow_inf_nan=False)]


class DriverSettings(_Section):
    type: Literal["sim", "serial", "can", "replay"] = "sim"
    port: str | None = Field(default=None, description="serial device path or pyserial URL; for replay, the log")
    baudrate: int = Field(default=921600, gt=0)
    scale_m_per_count: float = Field(default=1e-7, gt=0, description="spring sensor resolution")
    noise_m: float = Field(default=1e-6, ge=0, description="simulated sensor noise, 1 sigma")
    # "none": nothing hung until asked (sim-load); "bench_ii": a new load every 2 s, to watch the stream move.
    schedule: Literal["bench_ii", "none"] = "none"
    damping_n_s_per_m: float | None = Field(
        default=None, gt=0, description="simulated bench with dynamics, cable damping"
    )
    ramp_s: float = Field(default=0.0, ge=0, description="the simulated loads ramp over this time (with dynamics)")
    stiffness_scale: float = Field(default=1.0, gt=0, description="the simulated springs are this many times stiffer")
    mass_scale: float = Field(default=1.0, gt=0, description="the simulated mobile part A is this many times heavier")
    orientations: str | None = Field(
        default=None,
        description="the simulated bench turns through these poses: 'tilt' (upright, +-90 deg about x and y), "
        "or a list such as '0,x:90,y:-45' (axis and degrees, B in the world)",
    )
    orientation_hold_s: float = Field(default=3.0, gt=0, description="each simulated pose is held this long, s")
    com_offset_mm: list[Annotated[float, Field(allow_inf_nan=False)]] | None = Field(
        default=None,
        min_length=2,
        max_length=3,
        description="the simulated A's centre of mass moved by this, mm, A frame",
    )
    bus: dict[str, Any] = Field(
        default_factory=lambda: {"interface": "virtual", "channel": "miri"},
        description="CAN: handed to can.Bus as it is (interface, channel, bitrate, ...)",
    )
    simulate: bool = Field(default=False, description="CAN: run the simulated bench on the virtual bus in this process")
    stuck_after: int = Field(
        default=200, ge=0, description="CAN: identical counts in a row that make a channel stuck; 0: off"
    )
    sensor_noise_m: Metres | list[Metres] = Field(
        default=1e-6,
        description="declared noise of each spring sensor, 1 sigma, m: one value, or one per cable in the "
        "mechanism's order; with the resolution (the driver's scale) it sets sigma and validity",
    )
    stiffness_uncertainty: Relative | list[Relative] = Field(
        default=0.0,
        description="declared uncertainty of each spring's rate against the mechanism file, relative, 1 sigma "
        "(0.1 for stock springs of +-10 %): it widens sigma and the consistency tests under load",
    )

    @model_validator(mode="after")
    def _hold_needs_orientations(self) -> DriverSettings:
        # Not "was it set": a dump of the settings (a recording's) sets every field, the default too.
        default = type(self).model_fields["orientation_hold_s"].default
        if self.orientation_hold_s != default and self.orientations is None:
            raise ValueError("orientation_hold_s (--sim-orientation-hold) goes with orientations (--sim-orientations)")
        return self

    @model_validator(mode="after")
    def _ramp_needs_dynamics(self) -> DriverSettings:
        if self.ramp_s > 0 and self.damping_n_s_per_m is None:
            raise ValueError(
                "ramp_s (--sim-ramp) needs damping_n_s_per_m (--sim-damping): without dynamics the "
                "simulated bench jumps from balance to balance, it cannot follow a ramp"
            )
        return self


class ValiditySettings(_Section):
    alpha: float = Field(
        default=1e-3, gt=0, lt=0.1, description="false-alarm rate of each consistency test on a clean bench"
    )
    windows: list[Annotated[int, Field(ge=2, le=100_000)]] = Field(
        default=[8, 256],
        min_length=1,
        max_length=8,
        description="sliding windows of the noise-level test, 2 to 100,000 samples",
    )
    max_condition: float = Field(default=1e3, gt=1, description="Q's condition number above which a reading is invalid")

    def config(self) -> ValidityConfig:
        return ValidityConfig(self.alpha, tuple(self.windows), self.max_condition)


class ApiSettings(_Section):
    enabled: bool = True
    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=0, le=65535)
    cors_origins: list[str] = Field(default_factory=list, description="origins allowed cross-origin; none by default")
    max_body_bytes: int = Field(default=65_536, ge=1024, description="larger request bodies get 413")


class ZenohSettings(_Section):
    enabled: bool = True
    mode: Literal["peer", "client", "router"] = "peer"
    listen: list[str] | None = Field(default=None, description="tcp/127.0.0.1:7447 unless a zenoh config file says")
    connect: list[str] = []
    config_file: Path | None = Field(default=None, description="a zenoh configuration file; ZENOH_CONFIG if unset")
    encoding: Literal["json", "binary"] = "json"
    lowpass_hz: float | None = Field(default=None, gt=0, description="also publish a low-pass filtered wrench")


class Ros2Settings(_Section):
    enabled: bool = Field(default=False, description="also be a ROS 2 node on rmw_zenoh (--ros2)")
    domain_id: int | None = Field(
        default=None, ge=0, le=232, description="the ROS 2 domain; ROS_DOMAIN_ID when unset, else 0"
    )
    tare_service: bool = Field(default=True, description="serve /miri/<device>/tare (std_srvs/srv/Trigger)")


Quaternion = Annotated[list[Annotated[float, Field(allow_inf_nan=False)]], Field(min_length=4, max_length=4)]


class ActuationSettings(_Section):
    accept_commands: bool = Field(
        default=False,
        description="take CRTK commands on zenoh (miri/<device>/state_command, move_cp, servo_cp, move_jp, "
        "servo_jp): they move hardware, so off unless said; the REST commands need the token",
    )
    watchdog_s: float = Field(default=0.1, gt=0, le=10, description="no servo setpoint for this long: hold, s")
    move_speed_m_s: float = Field(default=5e-3, gt=0, le=0.1, description="a move_cp's top speed of P, m/s")
    drives: Literal["sim", "canopen", "sim-canopen", "sim-socketcand"] = Field(
        default="sim",
        description="the motors' drives: 'sim' (the simulator's, called in this process), 'canopen' (CiA 402 "
        "drives in CSP on canopen_bus), 'sim-canopen' and 'sim-socketcand' (the simulator's drives served as "
        "CANopen nodes, on python-can's virtual bus or over socketcand on 127.0.0.1, driven as hardware is)",
    )
    canopen_bus: dict[str, Any] = Field(
        default_factory=dict,
        description="drives = 'canopen': the bus, handed to can.Bus as it is (interface, channel, bitrate, ...)",
    )
    node_ids: list[Annotated[int, Field(ge=1, le=127)]] | None = Field(
        default=None, description="each cable's drive's CANopen node id, in cable order (default 1, 2, ...)"
    )
    sync_period_s: float = Field(
        default=5e-3,
        gt=0,
        le=0.1,
        description="CANopen SYNC period, s: the drives take a target at each (5 ms: 8 drives' PDOs are 5,000 "
        "frames a second, 60 % of a 1 Mbit/s bus)",
    )
    heartbeat_timeout_s: float = Field(
        default=0.1, gt=0, le=10, description="a CANopen drive unheard this long is a fault, s"
    )


class GravitySettings(_Section):
    source: Literal["auto", "fixed", "driver", "arm"] = Field(
        default="auto",
        description="where the base's orientation comes from: 'fixed' (the file's, or PUT /api/v1/gravity), "
        "'driver' (the simulator's, a recording's), 'arm' (a robot arm's pose on zenoh, arm_key); 'auto': "
        "the driver's for the simulator and an MCAP replay, else fixed",
    )
    arm_key: str | None = Field(
        default=None,
        description="zenoh key of the arm's pose: CRTK measured_cp as JSON, or PoseStamped in CDR (a ROS 2 "
        "topic on rmw_zenoh: <domain>/<topic>/**)",
    )
    max_age_s: float = Field(
        default=0.1, gt=0, le=60, description="an arm pose older than this makes the reading invalid, s"
    )
    mount_rotation: Quaternion = Field(
        default=[0.0, 0.0, 0.0, 1.0], description="B in the arm's measured frame (the instrument's mount), x y z w"
    )
    world_rotation: Quaternion = Field(
        default=[0.0, 0.0, 0.0, 1.0], description="the arm's base frame in the world (whose gravity is -z), x y z w"
    )
    clock: Literal["arrival", "stamp"] = Field(
        default="arrival",
        description="pair samples and poses by the host's arrival time, or by the poses' own stamps "
        "(synchronised clocks)",
    )

    @model_validator(mode="after")
    def _arm_needs_key(self) -> GravitySettings:
        if self.source == "arm" and not self.arm_key:
            raise ValueError(
                "gravity.source 'arm' needs gravity.arm_key, the zenoh key of the arm's pose (--arm-pose KEY)"
            )
        return self


class LimitSettings(_Section):
    force_n: list[float] | None = Field(default=None, min_length=3, max_length=3, description="|F| limit per axis, N")
    torque_nm: list[float] | None = Field(
        default=None, min_length=3, max_length=3, description="|M| limit per axis, N m"
    )


class RecordSettings(_Section):
    path: Path | None = Field(
        default=None,
        description="record to this MCAP file (--record); with rotation, PATH-0001.mcap, PATH-0002.mcap, ...",
    )
    rotate_mb: float | None = Field(default=None, gt=0, description="start a new file after this many MB (1e6 bytes)")
    rotate_s: float | None = Field(default=None, gt=0, description="start a new file after this many seconds")
    experiments: bool = Field(default=True, description="record each experiment run as run.mcap in its folder")

    @model_validator(mode="after")
    def _mcap(self) -> RecordSettings:
        if self.path is not None and self.path.suffix.lower() != ".mcap":
            raise ValueError(f"{self.path}: a recording's file name ends in .mcap (the format is MCAP)")
        if (self.rotate_mb or self.rotate_s) and self.path is None:
            raise ValueError("rotate_mb and rotate_s need a path to record to (--record PATH.mcap)")
        return self


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="DAQ_", env_nested_delimiter="__", extra="forbid", allow_inf_nan=False)

    mechanism: str = "mm2_bench_ii"
    model: Literal["exact", "paper"] = "exact"
    rate_hz: float = Field(default=1000.0, gt=0, le=100_000)
    duration_s: float | None = Field(default=None, gt=0)
    device_id: str = Field(default="bench", pattern=r"^[A-Za-z0-9_\-]+$")
    status_line: bool = True
    data_dir: Path = Field(
        default_factory=lambda: Path(platformdirs.user_data_dir("miri-daq")),
        description="tare, calibrations and experiment runs",
    )
    token: str | None = Field(
        default=None, description="bearer token for mutating endpoints; DAQ_TOKEN; random if unset"
    )
    driver: DriverSettings = DriverSettings()
    api: ApiSettings = ApiSettings()
    zenoh: ZenohSettings = ZenohSettings()
    ros2: Ros2Settings = Ros2Settings()
    limits: LimitSettings = LimitSettings()
    gravity: GravitySettings = GravitySettings()
    actuation: ActuationSettings = ActuationSettings()
    validity: ValiditySettings = ValiditySettings()
    record: RecordSettings = RecordSettings()
    rerun: str | None = Field(default=None, description="save:FILE, spawn, connect:URL or serve")
    channel: list[ChannelConfig] = Field(default_factory=list, description="CAN channels -> cables ([[channel]])")

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        sources: list[PydanticBaseSettingsSource] = [init_settings, env_settings]
        if (path := _toml_file.get()) is not None:
            sources.append(TomlConfigSettingsSource(settings_cls, toml_file=path, deep_merge=True))
        return tuple(sources)


class SettingsError(ValueError):
    pass


def load_settings(config_file: Path | None = None, **overrides: Any) -> Settings:
    """Settings from a TOML file (if given), the environment and explicit overrides (flags)."""
    if config_file is not None and not Path(config_file).is_file():
        raise SettingsError(f"{config_file}: no such configuration file")
    token = _toml_file.set(Path(config_file) if config_file else None)
    try:
        return Settings(**overrides)
    finally:
        _toml_file.reset(token)
