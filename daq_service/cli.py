"""``daq-service``: run the service, serve the simulated bench, re-process files, list mechanisms."""

from __future__ import annotations

import signal
import sys

if __name__ == "__main__" or sys.argv[0].endswith("daq-service"):
    # Run as the command: a Ctrl-C or SIGTERM while the modules load ends it as the signal does,
    # quietly (nothing has begun); main() takes both over before anything starts.
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)

import argparse
import errno
import logging
import math
import os
import select
import socket
import threading
import time
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any, NoReturn

import numpy as np
from pydantic import ValidationError

from daq_service import __version__

if TYPE_CHECKING:
    from daq_service.service import Service
    from daq_service.settings import Settings
    from estimators.mechanism import Mechanism
    from simulated_hw.bench import SimulatedBench
    from simulated_hw.can_device import SlcanDevice, SocketcandDevice

# What add_subparsers gives: add_parser makes one subcommand's parser.
Subparsers = argparse._SubParsersAction  # the stdlib's own name for it; argparse has no public one


class CliError(Exception):
    """A failure to report in one line, with a non-zero exit."""


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM, where a command has not taken the signal itself: it ends with 128 + the signal."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


_signals: list[int] = []  # every SIGINT and SIGTERM main() has taken


def _interrupted(signum: int, _frame: FrameType | None) -> None:
    _signals.append(signum)
    raise Interrupted(signum)


def _check_interrupted() -> None:
    """Raise the interrupt again if one was swallowed on the way (by a ctypes callback of numba's
    compiler, while the estimator loads): a Ctrl-C during the start is never lost."""
    if _signals:
        raise Interrupted(_signals[0])


class Parser(argparse.ArgumentParser):
    """argparse, with a mistake on the command line said in the one line every error takes, and no
    abbreviated flags (``--rat 3`` is a mistake, not ``--rate 3``)."""

    def __init__(self, *args: Any, **kw: Any) -> None:
        kw.setdefault("allow_abbrev", False)
        super().__init__(*args, **kw)

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"daq-service: error: {message} (see {self.prog} --help)\n")


def finite(text: str) -> float:
    """A number argument: NaN and infinities are refused by name, not let through to a bound."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r}: give a finite number")
    return value


def positive(text: str) -> float:
    if (value := finite(text)) <= 0:
        raise argparse.ArgumentTypeError(f"{text!r}: give a number above 0")
    return value


def _add_run(sub: Subparsers[Parser]) -> None:
    p = sub.add_parser("run", help="run the acquisition service (the simulated MM2 bench by default)")
    p.add_argument("--config", type=Path, help="TOML settings file")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--sim", action="store_true", help="the simulated bench in-process (the default driver)")
    src.add_argument("--serial", metavar="PORT", help="a serial device path or pyserial URL")
    src.add_argument(
        "--replay",
        metavar="FILE",
        help="stream a recording as if live: a python-can log (.asc, .blf, .log, .csv) or an MCAP recording "
        "(.mcap, from --record: its raw samples at their own pace; give the recording's --mechanism)",
    )
    src.add_argument(
        "--can-sim",
        action="store_true",
        help="the CAN driver, with the simulated bench on python-can's virtual bus in this process",
    )
    p.add_argument(
        "--can-fd",
        action="store_true",
        help="with --can-sim: CAN FD, a sample in one frame (the bus's fd = true; elsewhere set it in [driver.bus])",
    )
    p.add_argument("--mechanism", help="packaged mechanism name or a mechanism file")
    p.add_argument("--model", choices=["exact", "paper"], help="wrench model")
    p.add_argument("--rate", type=positive, dest="rate_hz", help="sample rate of the simulated bench, Hz")
    p.add_argument("--duration", type=positive, dest="duration_s", help="stop after this many seconds")
    p.add_argument(
        "--schedule",
        choices=["bench_ii", "none"],
        help="load schedule of the simulated bench: none (the default: nothing hung until sim-load) or "
        "bench_ii (a new load every 2 s)",
    )
    p.add_argument(
        "--sim-damping",
        type=finite,
        metavar="N_S_PER_M",
        help="simulate the bench's dynamics, with this damping per cable (N s/m)",
    )
    p.add_argument("--sim-ramp", type=finite, metavar="S", help="with --sim-damping: each load ramps over S seconds")
    p.add_argument("--api-host")
    p.add_argument("--api-port", type=int)
    p.add_argument(
        "--cors-origin", action="append", metavar="ORIGIN", help="allow this origin cross-origin (repeatable)"
    )
    p.add_argument("--no-api", action="store_true", help="no REST server")
    p.add_argument("--zenoh-listen", action="append", metavar="EP", help="zenoh listen endpoint (repeatable)")
    p.add_argument("--zenoh-connect", action="append", metavar="EP", help="zenoh endpoint to connect to (repeatable)")
    p.add_argument("--zenoh-config", type=Path, help="zenoh configuration file (json5)")
    p.add_argument("--no-zenoh", action="store_true", help="do not publish on zenoh")
    p.add_argument("--zenoh-mode", choices=["peer", "client", "router"])
    p.add_argument("--zenoh-encoding", choices=["json", "binary"], help="the streams' encoding (binary: see README)")
    p.add_argument("--lowpass", type=positive, metavar="HZ", help="also publish measured_cf_filtered at this cut-off")
    p.add_argument("--ros2", action="store_true", help="also a ROS 2 node on rmw_zenoh: topics under /miri/<device>/")
    p.add_argument(
        "--ros-domain-id", type=int, metavar="N", help="with --ros2: the ROS 2 domain (default ROS_DOMAIN_ID, else 0)"
    )
    p.add_argument("--force-limit", type=finite, nargs=3, metavar="N", help="|F| limits per axis: events and flags")
    p.add_argument("--torque-limit", type=finite, nargs=3, metavar="NM", help="|M| limits per axis")
    p.add_argument("--device-id")
    p.add_argument("--data-dir", type=Path, help="tare, calibrations, runs (default: the user data folder)")
    p.add_argument("--token", help="bearer token for mutating endpoints (or DAQ_TOKEN); random when unset")
    p.add_argument(
        "--sim-stiffness-scale",
        type=finite,
        metavar="S",
        help="the simulated springs are S times as stiff as the mechanism file says",
    )
    p.add_argument(
        "--sim-mass-scale", type=positive, metavar="S", help="the simulated A is S times as heavy as the file says"
    )
    p.add_argument(
        "--sim-com-offset-mm",
        type=finite,
        nargs=3,
        metavar=("DX", "DY", "DZ"),
        help="the simulated A's centre of mass this far (mm, A frame) from where the file says",
    )
    p.add_argument(
        "--sim-orientations",
        metavar="SPEC",
        help="the simulated bench turns through poses: tilt (upright, +-90 deg about x and y) or e.g. '0,x:90,y:-45'"
        " (B in the world, gravity -z; a planar mechanism upright lies flat: its file's gravity is x:90)",
    )
    p.add_argument(
        "--sim-orientation-hold", type=positive, metavar="S", help="with --sim-orientations: each pose held S seconds"
    )
    p.add_argument(
        "--arm-pose",
        metavar="KEY",
        help="gravity from a robot arm's pose on this zenoh key (CRTK measured_cp JSON, or ROS 2 PoseStamped)",
    )
    p.add_argument(
        "--arm-max-age", type=positive, metavar="S", help="with --arm-pose: an older pose makes readings invalid"
    )
    p.add_argument(
        "--accept-commands",
        action="store_true",
        default=None,
        help="a mechanism with motors: take CRTK commands on zenoh (they move hardware: off unless said)",
    )
    p.add_argument(
        "--drives",
        choices=["sim", "canopen", "sim-canopen", "sim-socketcand"],
        help="a mechanism with motors: its drives ('canopen' on [actuation] canopen_bus; 'sim-canopen' and "
        "'sim-socketcand': the simulator's drives as CANopen nodes, on the virtual bus or over socketcand)",
    )
    p.add_argument(
        "--stiffness-uncertainty",
        type=finite,
        metavar="U",
        help="declared uncertainty of the springs' rates, relative 1 sigma (0.1 for +-10 %%): widens sigma "
        "and the consistency tests under load",
    )
    p.add_argument("--sensor-noise", type=finite, metavar="M", help="declared spring-sensor noise, 1 sigma, m")
    p.add_argument("--rerun", metavar="TARGET", help="the bench in rerun: save:FILE, spawn, connect:URL or serve")
    p.add_argument("--quiet", action="store_true", help="no live status line")
    p.add_argument(
        "--record",
        type=Path,
        metavar="PATH.mcap",
        help="record raw samples, readings (ROS 2 messages), events and context in MCAP ([record] path); "
        "with rotation the files are PATH-0001.mcap, PATH-0002.mcap, ...",
    )
    p.add_argument(
        "--record-rotate-mb", type=positive, metavar="MB", help="with --record: a new file every MB megabytes"
    )
    p.add_argument("--record-rotate-s", type=positive, metavar="S", help="with --record: a new file every S seconds")


def _add_sim(sub: Subparsers[Parser]) -> None:
    p = sub.add_parser("sim", help="the simulated bench as a device in its own process")
    p.add_argument("--mechanism", default="mm2_bench_ii")
    link = p.add_mutually_exclusive_group(required=True)
    link.add_argument(
        "--serial-link",
        action="store_true",
        help="open a pseudo-terminal and stream serial frames on it (its path is printed)",
    )
    link.add_argument(
        "--can",
        choices=["virtual", "slcan", "socketcand"],
        help="be a CAN device: slcan on a pseudo-terminal, or a socketcand gateway on 127.0.0.1",
    )
    p.add_argument(
        "--can-fd",
        action="store_true",
        help="with --can slcan: a sample in one CAN FD frame (python-can's socketcand has no FD frames)",
    )
    p.add_argument("--rate", type=positive, default=1000.0, help="Hz")
    p.add_argument("--schedule", choices=["bench_ii", "none"], default="bench_ii")
    p.add_argument("--noise", type=finite, default=1e-6, help="sensor noise, m (1 sigma)")
    p.add_argument("--damping", type=positive, metavar="N_S_PER_M", help="simulate dynamics with this cable damping")
    p.add_argument("--corrupt-rate", type=finite, default=0.0, help="fraction of frames with a corrupted byte")
    p.add_argument("--drop-rate", type=finite, default=0.0, help="fraction of frames never sent")
    p.add_argument("--bus-error-rate", type=finite, default=0.0, help="CAN: error frames per cycle")
    p.add_argument("--port", type=int, default=0, help="socketcand: TCP port (0: any free one, printed)")
    p.add_argument("--duration", type=positive, help="s")
    p.epilog = (
        "While it runs, a CAN device takes one JSON command a line on standard input: "
        '{"fault": "loss"|"corrupt"|"bus_errors", "rate": F}, {"fault": "stuck", "channel": I}, '
        '{"fault": "burst", "seconds": S, "sigma_m": M}, {"fault": "disconnect", "seconds": S}, '
        '{"fault": "shuffle"} (each cycle\'s frames in a random order), {"fault": "clear"}.'
    )


def _add_estimate(sub: Subparsers[Parser]) -> None:
    p = sub.add_parser("estimate", help="re-process a CSV or Parquet file of spring elongations (mm, from the tare)")
    p.add_argument("--mechanism", required=True)
    p.add_argument("--input", type=Path, required=True, help="CSV, or Parquet when it ends in .parquet")
    p.add_argument("--output", type=Path, required=True, help="CSV, or Parquet when it ends in .parquet")
    p.add_argument("--model", choices=["exact", "paper"], default="exact")
    p.add_argument(
        "--sensor-noise-m",
        type=finite,
        help="declared noise of each spring sensor, 1 sigma, m (sets sigma and the validity tests; 1e-6)",
    )
    p.add_argument("--resolution-m", type=finite, help="one count of the spring sensors, m (1e-7)")
    p.add_argument("--stiffness-uncertainty", type=finite, help="declared spring-rate uncertainty, relative 1 sigma")
    p.add_argument("--config", type=Path, help="the service's TOML: its [validity] and driver noise model apply")


def _add_client(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--url", default=os.environ.get("DAQ_URL", "http://127.0.0.1:8000"), help="the running service (or DAQ_URL)"
    )
    p.add_argument("--token", help="bearer token (or DAQ_TOKEN)")


def parser() -> argparse.ArgumentParser:
    ap = Parser(prog="daq-service", description=__doc__)
    ap.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    ap.add_argument("-v", "--verbose", action="store_true")
    sub = ap.add_subparsers(dest="command", required=True, parser_class=Parser)
    _add_run(sub)
    _add_sim(sub)
    _add_estimate(sub)
    ex = sub.add_parser(
        "experiment", help="run a bench protocol (bench_i, bench_ii or a file): MF beside CF, MD beside CD"
    )
    ex.add_argument("--protocol", required=True)
    ex.add_argument("--sim", action="store_true", help="on the simulator, which hangs each load itself")
    ex.add_argument("--serial", metavar="PORT", help="on a serial device: the operator hangs the weights")
    ex.add_argument("--config", type=Path, help="settings file (a CAN device, for example)")
    ex.add_argument("--data-dir", type=Path)
    ex.add_argument("--model", choices=["exact", "paper"])
    ex.add_argument("--notes", default="")
    ex.add_argument("--sim-stiffness-scale", type=positive, metavar="S")
    ex.add_argument("--stiffness-uncertainty", type=finite, metavar="U")
    ex.add_argument("--sim-damping", type=positive, metavar="N_S_PER_M")
    ta = sub.add_parser("tare", help="tare a running service (POST /api/v1/tare), or show or roll back its zeros")
    ta.add_argument(
        "action",
        nargs="?",
        choices=["take", "show", "history", "rollback"],
        default="take",
        help="take (the default) a new zero; show the one in use; history of those before; rollback to the one before",
    )
    ta.add_argument("--samples", type=int, default=500)
    ta.add_argument(
        "--allow-loaded",
        action="store_true",
        help="tare even though the bench looks loaded (a simulated load hung, or far from the zero in use)",
    )
    _add_client(ta)
    ru = sub.add_parser("runs", help="experiments on a running service: start one and follow it, list, show, cancel")
    ru.add_argument("action", choices=["start", "list", "show", "cancel"])
    ru.add_argument("what", nargs="?", help="start: the protocol (bench_i, bench_ii); show, cancel: the run's id")
    ru.add_argument("--notes", default="", help="start: notes kept in the run's metadata.json")
    ru.add_argument("--no-wait", action="store_true", help="start: return at once instead of following the run")
    _add_client(ru)
    sl = sub.add_parser("sim-load", help="hang a load on a running service's simulated bench (POST /api/v1/sim/load)")
    sl.add_argument(
        "force",
        type=finite,
        nargs="*",
        metavar="F",
        help="FX FY [FZ], N at P, B frame (0 0 0 takes the load off); none: show what is hung",
    )
    sl.add_argument("--schedule", action="store_true", help="give the bench back to its schedule")
    _add_client(sl)
    gr = sub.add_parser(
        "gravity",
        help="gravity in B on a running service: show it, or say the bench is tilted by hand (PUT /api/v1/gravity)",
    )
    how = gr.add_mutually_exclusive_group()
    how.add_argument(
        "--rotation",
        type=finite,
        nargs=4,
        metavar=("X", "Y", "Z", "W"),
        help="B's orientation in the world (gravity -z)",
    )
    how.add_argument("--gravity", type=finite, nargs=3, metavar=("GX", "GY", "GZ"), help="gravity in B, m/s^2")
    how.add_argument("--reset", action="store_true", help="back to the mechanism file's gravity (upright)")
    _add_client(gr)
    ca = sub.add_parser(
        "calibrate",
        help="calibration on a running service, step by step: with known loads, or (new --mass) A's mass and "
        "centre of mass from unloaded poses",
    )
    ca.add_argument(
        "action",
        choices=[
            "new",
            "point",
            "fit",
            "apply",
            "show",
            "history",
            "rollback",
            "mass",
            "mass-history",
            "mass-rollback",
        ],
    )
    ca.add_argument("--session", help="session id (point, fit, apply)")
    ca.add_argument(
        "--mass",
        action="store_true",
        help="new: a mass calibration (a point per pose of the base, nothing hung; fit: mass and centre of mass)",
    )
    ca.add_argument(
        "--force", type=finite, nargs="+", metavar="F", help="point: the applied force at P, N (not for --mass)"
    )
    ca.add_argument("--displacement", type=finite, nargs="+", metavar="D", help="point: measured tip displacement, m")
    ca.add_argument(
        "--torque", type=finite, nargs=3, metavar="T", help="point: the applied torque at P, N m (to correct torque)"
    )
    ca.add_argument(
        "--implausible-ok",
        action="store_true",
        help="point: add it even when its estimate is far from the applied force",
    )
    ca.add_argument(
        "--kind",
        choices=["auto", "matrix", "gain"],
        default="auto",
        help="fit: a matrix (refused, naming the missing directions, when the points do not span the "
        "force space), the gain VF, or auto: the matrix when it may be made",
    )
    ca.add_argument("--print-id", action="store_true", help="new: print only the new session's id (for a script)")
    ca.add_argument("--samples", type=int, default=500)
    _add_client(ca)
    rl = sub.add_parser(
        "replay",
        help="re-process a recording: an MCAP file (--record) through the live pipeline, or a python-can log",
        description="FILE.mcap (a recording of daq-service run --record): its raw samples through the live "
        "pipeline's own code, with the recording's context (mechanism, model, noise, validity, limits, the tares "
        "and calibrations at the samples they applied to) unless --mechanism, --model or --calibration say "
        "otherwise. --output by its extension: .csv or .parquet (columns seq, t, t_device, status, fx fy fz (N), "
        "mx my mz (N m), tip_dx tip_dy tip_dz (m), valid, sigma_fx sigma_fy sigma_fz (N), residual_m, chi2, "
        "iterations, reason, fx_uncalibrated fy_uncalibrated fz_uncalibrated: estimate's columns, seq first), or "
        ".mcap (the recording's channels, the readings made again). Any other FILE: a python-can log through the "
        "CAN decoder and the estimator to CSV (--mechanism needed).",
    )
    rl.add_argument("log", type=Path, metavar="FILE")
    rl.add_argument("--mechanism", help="packaged name or file (an MCAP recording: its own mechanism by default)")
    rl.add_argument("--output", type=Path, required=True, help=".csv, .parquet, or .mcap (from an MCAP recording)")
    rl.add_argument("--model", choices=["exact", "paper"], help="wrench model (default: the recording's; a log: exact)")
    rl.add_argument(
        "--calibration",
        type=Path,
        metavar="FILE",
        help="MCAP: apply this calibration (a calibration JSON as the bench stores it) to every sample, "
        "instead of the recorded ones",
    )
    rl.add_argument("--config", type=Path, help="device configuration with the [[channel]] entries of the recording")
    sub.add_parser("mechanisms", help="list the packaged mechanism files")
    an = sub.add_parser("analyze", help="stability of a mechanism's balance: stiffness, eigenvalues, Q's conditioning")
    an.add_argument("--mechanism", required=True)
    an.add_argument("--load", type=finite, nargs="+", metavar="F", help="force at P, N, B frame (2 or 3 numbers)")
    an.add_argument("--json", action="store_true", help="print JSON")
    rp = sub.add_parser("reproduce", help="the paper's multibody scenarios (Fig. 17-21): tables, plots, summary.json")
    rp.add_argument("--out", type=Path, required=True)
    rp.add_argument("--workers", type=int, default=2)
    co = sub.add_parser("console", help="a terminal console: live wrench, rate, latency and state of devices")
    co.add_argument("--connect", action="append", metavar="EP", help="zenoh endpoint (repeatable)")
    co.add_argument("--device", default="*", help="one device id, or all (*)")
    co.add_argument("--mode", choices=["peer", "client"], default="peer")
    co.add_argument("--duration", type=positive, help="stop after S seconds")
    cr = sub.add_parser("crtk", help="CRTK commands to an actuated device over zenoh (it runs with --accept-commands)")
    cr.add_argument("--connect", action="append", metavar="EP", help="zenoh endpoint (repeatable)")
    cr.add_argument("--device", default="bench", help="the device id")
    cr.add_argument("--mode", choices=["peer", "client"], default="peer")
    cr.add_argument("--zenoh-config", type=Path, metavar="FILE", help="a zenoh configuration (TLS, credentials)")
    cr.add_argument("--timeout", type=positive, default=30.0, help="s to wait for the device's answer")
    crs = cr.add_subparsers(dest="action", required=True)
    crs.add_parser("status", help="the device's operating_state now (state, is_homed, is_busy)")
    st = crs.add_parser("state", help="state_command: enable, disable, home, pause, resume")
    st.add_argument("what", choices=["enable", "disable", "home", "pause", "resume"])
    mc = crs.add_parser("move-cp", help="move_cp: P to X Y Z (m, B frame), A upright unless --orientation")
    mc.add_argument("position", type=finite, nargs=3, metavar="X")
    mc.add_argument("--orientation", type=finite, nargs=4, metavar="Q", help="A in B, x y z w")
    mc.add_argument(
        "--relative", action="store_true", help="X Y Z from P's goal now (else where P is), A's orientation kept"
    )
    mj = crs.add_parser("move-jp", help="move_jp: the motors to these angles (rad, in cable order)")
    mj.add_argument("position", type=finite, nargs="+", metavar="RAD")
    ci = crs.add_parser("circle", help="servo_cp on a circle in B's x-y plane, starting where P is")
    ci.add_argument("--radius", type=positive, default=1e-3, help="m")
    ci.add_argument("--hz", type=positive, default=1.0, help="turns a second")
    ci.add_argument("--rate", type=positive, default=1000.0, help="setpoints a second")
    ci.add_argument("--duration", type=positive, default=5.0, help="s")
    so = sub.add_parser("soak", help="the whole pipeline for a while, under load: lost samples, memory, latency")
    so.add_argument("--duration", type=positive, default=60.0, help="s, after 5 s of warm-up")
    so.add_argument("--rate", type=positive, default=1000.0, help="Hz")
    so.add_argument("--sse-clients", type=int, default=0, help="dashboard streams attached")
    so.add_argument("--rest-rps", type=finite, default=0.0, help="REST requests a second")
    so.add_argument("--encoding", choices=["json", "binary"], default="json", help="the zenoh streams' encoding")
    so.add_argument(
        "--serial-link",
        action="store_true",
        help="the simulator as a device in its own process, over a pseudo-terminal",
    )
    so.add_argument("--ros2", action="store_true", help="the service a ROS 2 node; the console on its WrenchStamped")
    so.add_argument("--json", action="store_true")
    cp = sub.add_parser(
        "campaign", help="the fault campaign on the simulator: readings published valid against the truth"
    )
    cp.add_argument(
        "--samples", type=int, default=6000, help="device samples per fault (the fault in the middle third)"
    )
    cp.add_argument("--mechanism", default="mm2_bench_ii")
    cp.add_argument("--only", action="append", metavar="TEXT", help="only faults whose name contains TEXT")
    cp.add_argument("--out", type=Path, help="write each fault's elongations and truth as CSV, and campaign.json")
    cp.add_argument("--json", action="store_true", help="the outcomes as JSON instead of a table")
    b = sub.add_parser("bench", help="benchmark: every figure of the README's Measured table, beside its baseline")
    b.add_argument("--seconds", type=positive, default=10.0, help="length of each stream run, s")
    return ap


def _run_overrides(a: argparse.Namespace) -> dict:
    o: dict = {
        k: v
        for k in ("mechanism", "model", "rate_hz", "duration_s", "device_id", "data_dir", "token", "rerun")
        if (v := getattr(a, k)) is not None
    }
    driver: dict = {}
    if a.sim:
        driver["type"] = "sim"
    if a.serial:
        driver.update(type="serial", port=a.serial)
    if a.replay:
        driver.update(type="replay", port=a.replay)
    if a.can_sim:
        bus = {"interface": "virtual", "channel": "miri", **({"fd": True} if a.can_fd else {})}
        driver.update(type="can", simulate=True, bus=bus)
    elif a.can_fd:
        raise CliError("--can-fd goes with --can-sim; for a CAN bus of a --config file, set fd = true in [driver.bus]")
    if a.schedule:
        driver["schedule"] = a.schedule
    if a.sim_damping is not None:
        driver["damping_n_s_per_m"] = a.sim_damping
    if a.sim_ramp is not None:
        driver["ramp_s"] = a.sim_ramp
    if a.sim_stiffness_scale is not None:
        driver["stiffness_scale"] = a.sim_stiffness_scale
    if a.sim_mass_scale is not None:
        driver["mass_scale"] = a.sim_mass_scale
    if a.sim_com_offset_mm is not None:
        driver["com_offset_mm"] = a.sim_com_offset_mm
    if a.sim_orientations is not None:
        driver["orientations"] = a.sim_orientations
    if a.sim_orientation_hold is not None:  # the settings refuse it without orientations (here or in --config)
        driver["orientation_hold_s"] = a.sim_orientation_hold
    gravity: dict = {}
    if a.arm_pose:
        gravity.update(source="arm", arm_key=a.arm_pose)
    if a.arm_max_age is not None:
        if not a.arm_pose:
            raise CliError("--arm-max-age goes with --arm-pose")
        gravity["max_age_s"] = a.arm_max_age
    if gravity:
        o["gravity"] = gravity
    actuation: dict = {}
    if a.accept_commands:
        actuation["accept_commands"] = True
    if a.drives:
        actuation["drives"] = a.drives
    if actuation:
        o["actuation"] = actuation
    if a.stiffness_uncertainty is not None:
        driver["stiffness_uncertainty"] = a.stiffness_uncertainty
    if a.sensor_noise is not None:
        driver["sensor_noise_m"] = a.sensor_noise
    api = {
        k: v for k, v in (("host", a.api_host), ("port", a.api_port), ("cors_origins", a.cors_origin)) if v is not None
    }
    if a.no_api:
        api["enabled"] = False
    zen = {
        k: v
        for k, v in (
            ("listen", a.zenoh_listen),
            ("connect", a.zenoh_connect),
            ("config_file", a.zenoh_config),
            ("mode", a.zenoh_mode),
            ("encoding", a.zenoh_encoding),
            ("lowpass_hz", a.lowpass),
        )
        if v
    }
    lim = {k: v for k, v in (("force_n", a.force_limit), ("torque_nm", a.torque_limit)) if v}
    if lim:
        o["limits"] = lim
    if a.no_zenoh:
        zen["enabled"] = False
    ros2: dict = {}
    if a.ros2:
        ros2["enabled"] = True
    if a.ros_domain_id is not None:
        if not a.ros2:
            raise CliError("--ros-domain-id goes with --ros2")
        ros2["domain_id"] = a.ros_domain_id
    for name, section in (("driver", driver), ("api", api), ("zenoh", zen), ("ros2", ros2)):
        if section:
            o[name] = section
    if a.quiet:
        o["status_line"] = False
    rec = {
        k: v
        for k, v in (("path", a.record), ("rotate_mb", a.record_rotate_mb), ("rotate_s", a.record_rotate_s))
        if v is not None
    }
    if rec:
        o["record"] = rec
    return o


def api_socket(host: str, port: int) -> socket.socket:
    """The API's listening address, bound before anything starts: a port in use is a one-line
    error, not a URL and a token printed for a server that never listens."""
    try:
        family, kind, proto, _, address = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0]
    except socket.gaierror as exc:
        raise CliError(f"--api-host {host}: {exc.strerror}; give an address of this host (e.g. 127.0.0.1)") from None
    sock = socket.socket(family, kind, proto)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind(address)
    except OSError as exc:
        sock.close()
        fix = (
            "another daq-service (or another server) holds it: give --api-port <another port> (0 picks a free one)"
            if exc.errno == errno.EADDRINUSE
            else "give an address and port this host can listen on (--api-host, --api-port)"
        )
        raise CliError(f"the API cannot listen on {host}:{port}: {exc.strerror}; {fix}, or --no-api") from None
    return sock


def cmd_run(a: argparse.Namespace) -> int:
    from daq_service.service import Service
    from daq_service.settings import load_settings

    settings = load_settings(a.config, **_run_overrides(a))
    sock = api_socket(settings.api.host, settings.api.port) if settings.api.enabled else None
    try:
        service = Service(settings)
    except BaseException:
        if sock is not None:
            sock.close()
        raise
    started = False
    try:
        service.start()
        _check_interrupted()
        started = True
        _say_started(service, settings)
        return _serve(service, settings, sock) if sock is not None else _run_headless(service, settings)
    finally:
        # Whatever ends it (its end, a signal at any moment, an error): nothing is left running,
        # zenoh's threads included; the summary once it has run.
        service.stop(summary=started)
        if sock is not None:
            sock.close()


def _say_started(service: Service, settings: Settings) -> None:
    print(
        f"daq-service {__version__}: {service.mechanism.name} ({settings.model}), driver {settings.driver.type}, "
        f"device '{settings.device_id}'",
        file=sys.stderr,
    )
    if settings.driver.type == "sim":
        print(simulator_says(settings.driver.schedule), file=sys.stderr)
    if settings.zenoh.enabled:
        z = settings.zenoh
        where = (
            ", ".join(z.listen)
            if z.listen
            else ("as its configuration file says" if service.zenoh_config_file else "tcp/127.0.0.1:7447")
        )
        print(f"zenoh: {z.mode}, listening on {where}", file=sys.stderr)
    if (node := service.ros2_node) is not None:
        print(
            f"ROS 2 (rmw_zenoh): node {node.namespace}/{node.node_name}, domain {node.domain_id}, "
            f"topics {node.namespace}/measured_cf ...",
            file=sys.stderr,
        )


def _run_headless(service: Service, settings: Settings) -> int:
    """No API: until --duration, Ctrl-C or SIGTERM."""
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    if _signals:  # one that came before these handlers: the run ends now
        stop.set()
    stop.wait(settings.duration_s)
    return 0


def _serve(service: Service, settings: Settings, sock: socket.socket) -> int:
    import uvicorn

    from web.app import create_app
    from web.limits import exposure_warning

    if (warning := exposure_warning(settings.api.host)) is not None:
        print(warning, file=sys.stderr)
    app = create_app(settings, service)
    # A dashboard's event stream never ends by itself: without a bound, a graceful shutdown waits on it forever.
    config = uvicorn.Config(app, log_level="warning", lifespan="on", timeout_graceful_shutdown=2)
    server = uvicorn.Server(config)
    app.state.stopping = lambda: server.should_exit  # the event streams end as the server begins to stop

    def exit_now(*_: object) -> None:
        server.should_exit = True

    # A signal before uvicorn takes them, or after (uvicorn raises the one it caught again, to the
    # handlers it found): both end the server, with no KeyboardInterrupt, and the run ends here.
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, exit_now)
    if _signals:
        server.should_exit = True
    if settings.duration_s:
        timer = threading.Timer(settings.duration_s, exit_now)
        timer.daemon = True
        timer.start()
    host, port = sock.getsockname()[:2]
    print(f"REST: http://{_url_host(host)}:{port}/api/v1/health (OpenAPI at /docs)", file=sys.stderr)
    if service.token_generated:
        print(f"token for mutating endpoints (Authorization: Bearer ...): {service.token}", file=sys.stderr)
    for warning in service.bench.warnings:
        print(f"warning: {warning}", file=sys.stderr)
    server.run(sockets=[sock])
    return 0 if server.started or server.should_exit else 1


def _url_host(host: str) -> str:
    return f"[{host}]" if ":" in host else host


def simulator_says(schedule: str) -> str:
    """What the simulated bench is doing, in a line, at start."""
    if schedule == "bench_ii":
        return (
            "simulator: schedule bench_ii hangs a new load every 2 s (a tare is refused while one is hung; "
            "daq-service sim-load 0 0 0 takes it off and holds the bench unloaded)"
        )
    return "simulator: nothing hung at P; hang a load with daq-service sim-load FX FY FZ (N), 0 0 0 takes it off"


def cmd_sim(a: argparse.Namespace) -> int:
    from estimators.mechanism import load_mechanism
    from simulated_hw.bench import SimulatedBench
    from simulated_hw.schedule import make_schedule
    from simulated_hw.serial_device import PtySerialDevice, SerialFaults

    mech = load_mechanism(a.mechanism)
    bench = SimulatedBench(mech, make_schedule(a.schedule, mech.planar), a.rate, a.noise, damping_n_s_per_m=a.damping)
    if a.can:
        return _sim_can(a, mech, bench)
    device = PtySerialDevice(bench, SerialFaults(a.corrupt_rate, a.drop_rate))
    print(f"serial device: {device.path}", flush=True)
    try:
        device.run(a.duration)
    except KeyboardInterrupt:
        pass
    finally:
        device.close()
        print(
            f"sent {device.sent} frames, dropped {device.dropped}, corrupted {device.corrupted}, "
            f"lost to a full transmit buffer (the host not reading) {device.overflowed}",
            file=sys.stderr,
        )
    return 0


def _sim_can(a: argparse.Namespace, mech: Mechanism, bench: SimulatedBench) -> int:
    import json

    from drivers.can.channels import default_channels
    from simulated_hw.can_device import CanFaults, CanFrameSource, SlcanDevice, SocketcandDevice

    if a.can == "virtual":
        raise CliError(
            "python-can's virtual bus does not cross processes: run the simulator on it in the "
            "service's own process with `daq-service run --can-sim`"
        )
    faults = CanFaults(loss_rate=a.drop_rate, corrupt_rate=a.corrupt_rate, bus_error_rate=a.bus_error_rate)
    source = CanFrameSource(bench, default_channels(mech.cable_names), faults, fd=a.can_fd)
    device: SlcanDevice | SocketcandDevice
    if a.can == "slcan":
        device = SlcanDevice(source)
        print(f"slcan device: {device.path}", flush=True)
    else:
        try:
            device = SocketcandDevice(source, a.port)
        except ValueError as exc:  # --can-fd: python-can's socketcand client has no FD frames
            raise CliError(str(exc)) from None
        print(f"socketcand: 127.0.0.1:{device.port} channel can0", flush=True)
    device.start()
    t0 = time.monotonic()
    stdin, pending = sys.stdin.fileno(), b""  # raw reads: a buffered reader would hide lines from select
    try:
        while a.duration is None or time.monotonic() - t0 < a.duration:
            if stdin is None:  # standard input ended (</dev/null, a service manager): nothing more to read
                time.sleep(0.1)
                continue
            ready, _, _ = select.select([stdin], [], [], 0.1)
            if not ready:
                continue
            chunk = os.read(stdin, 4096)
            if not chunk:
                stdin = None
                continue
            *lines, pending = (pending + chunk).split(b"\n")
            for line in lines:
                try:
                    faults.apply(json.loads(line), bench.seq / bench.rate_hz)
                    print(f"fault: {line.decode().strip()}", file=sys.stderr, flush=True)
                except (ValueError, KeyError, TypeError) as exc:
                    print(f"bad command {line!r}: {exc}", file=sys.stderr, flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        device.close()
        print(
            f"sent {faults.sent} frames, dropped {faults.dropped}, corrupted {faults.corrupted}, "
            f"bus errors {faults.bus_errors}",
            file=sys.stderr,
        )
    return 0


def cmd_estimate(a: argparse.Namespace) -> int:
    from daq_service.offline import estimate_file
    from daq_service.settings import load_settings

    # The flags go through the service's own Settings: the same bounds, the same one-line errors.
    flags = {
        k: v
        for k, v in (
            ("sensor_noise_m", a.sensor_noise_m),
            ("stiffness_uncertainty", a.stiffness_uncertainty),
            ("scale_m_per_count", a.resolution_m),
        )
        if v is not None
    }
    s = load_settings(a.config, driver=flags) if flags else load_settings(a.config)
    run = estimate_file(
        a.mechanism,
        a.input,
        a.output,
        a.model,
        s.driver.sensor_noise_m,
        s.driver.scale_m_per_count,
        s.driver.stiffness_uncertainty,
        s.validity.config(),
    )
    print(
        f"{run.rows} rows in {run.seconds:.2f} s ({run.rows_per_s:,.0f} rows/s: read {run.read_s:.2f} s, "
        f"estimate {run.estimate_s:.2f} s, write {run.write_s:.2f} s; the estimator's start {run.start_s:.2f} s "
        f"and the interpreter's not counted) -> {a.output}",
        file=sys.stderr,
    )
    return 0


def cmd_experiment(a: argparse.Namespace) -> int:
    from daq_service.bench.experiments import SimOperator, TerminalOperator, load_protocol
    from daq_service.service import Service
    from daq_service.settings import load_settings

    protocol = load_protocol(a.protocol)
    driver: dict = {"type": "sim", "schedule": "none"} if a.sim or not (a.serial or a.config) else {}
    if a.serial:
        driver = {"type": "serial", "port": a.serial}
    if a.sim_stiffness_scale:
        driver["stiffness_scale"] = a.sim_stiffness_scale
    if a.stiffness_uncertainty is not None:
        driver["stiffness_uncertainty"] = a.stiffness_uncertainty
    if a.sim_damping:
        driver["damping_n_s_per_m"] = a.sim_damping
    over = {"mechanism": protocol.mechanism, "status_line": False, "zenoh": {"enabled": False}}
    over.update({k: v for k, v in (("data_dir", a.data_dir), ("model", a.model)) if v is not None})
    if driver:
        over["driver"] = driver
    settings = load_settings(a.config, **over)
    simulated = settings.driver.type == "sim"
    service = run = None
    signals: list[int] = []

    def stop(signum: int, _frame: FrameType | None) -> None:
        """The first Ctrl-C or SIGTERM ends the run at its next wait, its files written. Before the
        run there is nothing to save, and a second signal stops at once: either raises here."""
        signals.append(signum)
        if run is None or len(signals) > 1:
            raise KeyboardInterrupt
        run.stop("interrupted", f"interrupted by {signal.Signals(signum).name}")

    def progress(done: int, total: int) -> None:
        bar = "#" * done + "." * (total - done)
        print(f"\r[{bar}] step {done}/{total}", end="" if done < total else "\n", file=sys.stderr, flush=True)

    handlers = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            service = Service(settings)
            service.start()
            if signals:  # one swallowed on the way (by a ctypes callback of numba's compiler): never lost
                raise KeyboardInterrupt
            operator = SimOperator() if simulated else TerminalOperator()
            run = service.bench.experiments.begin(protocol, operator, a.notes, progress, settings)
            print(
                f"{protocol.name}: {protocol.description} ({len(protocol.steps)} steps, "
                f"{'simulated' if simulated else 'operator'}), run {run.id}",
                file=sys.stderr,
            )
            progress(0, len(protocol.steps))
            record = run.execute()
        except KeyboardInterrupt:
            if run is None:
                print("\ndaq-service: interrupted before the run began: nothing recorded", file=sys.stderr)
                return 128 + (signals[0] if signals else signal.SIGINT)
            record = run.record()  # a second signal while it ended: what it wrote is in its folder
        finally:
            for s, handler in handlers.items():
                signal.signal(s, handler)
        if service is not None:  # its summary line first: what ends the output is the run's own outcome
            service.stop()
        if record.rows:
            print(f"{'step':>4} {'MF (N)':>8} {'CF (N)':>8} {'err %':>7} {'MD (mm)':>8} {'CD (mm)':>8} {'err (mm)':>8}")
        for r in record.rows:
            md = "-" if r.md_m is None else f"{np.linalg.norm(r.md_m) * 1e3:.3f}"
            de = "-" if r.displacement_error_m is None else f"{r.displacement_error_m * 1e3:.4f}"
            print(
                f"{r.step:>4} {r.mf_magnitude_n:8.3f} {r.cf_magnitude_n:8.3f} {_pct(r.force_error_pct):>7} {md:>8} "
                f"{np.linalg.norm(r.cd_m) * 1e3:8.3f} {de:>8}"
            )
        done = f"{record.steps_done} of {record.steps_total} steps"
        if record.state == "completed":
            print(f"run folder: {record.folder}")
            return 0
        if signals:
            print(
                f"\ndaq-service: experiment {record.id} {record.state} after {done} ({record.error}): its "
                f"{'table, plot and metadata.json are' if record.rows else 'metadata.json is'} in {record.folder}",
                file=sys.stderr,
            )
            return 128 + signals[0]
        print(
            f"\ndaq-service: error: experiment {record.id} {record.state} after {done}: {record.error}; its "
            f"{'table, plot and metadata.json are' if record.rows else 'metadata.json is'} in {record.folder}",
            file=sys.stderr,
        )
        return 1
    finally:
        if service is not None:
            service.stop()


def _pct(value: float | None) -> str:
    """An error percentage, or "-" where there is none (a step with no load)."""
    return "-" if value is None else f"{value:.3f}"


def cmd_tare(a: argparse.Namespace) -> int:
    import json

    from daq_service.client import call

    if a.action == "take":
        body = {"samples": a.samples, **({"allow_loaded": True} if a.allow_loaded else {})}
        out = call(a.url, "POST", "/api/v1/tare", a.token, body)
    elif a.action == "rollback":
        out = call(a.url, "POST", "/api/v1/tare/rollback", a.token)
    else:
        out = call(a.url, "GET", "/api/v1/tare" + ("/history" if a.action == "history" else ""), a.token)
    print(json.dumps(out, indent=1))
    return 0


def cmd_gravity(a: argparse.Namespace) -> int:
    import json

    from daq_service.client import call

    if a.rotation:
        out = call(a.url, "PUT", "/api/v1/gravity", a.token, {"rotation": a.rotation})
    elif a.gravity:
        out = call(a.url, "PUT", "/api/v1/gravity", a.token, {"gravity": a.gravity})
    elif a.reset:
        out = call(a.url, "DELETE", "/api/v1/gravity", a.token)
    else:
        out = call(a.url, "GET", "/api/v1/gravity", a.token)
    print(json.dumps(out, indent=1))
    return 0


def cmd_runs(a: argparse.Namespace) -> int:
    """Experiments on a running service. ``start`` follows the run to its end (a Ctrl-C cancels it)
    and prints its rows; the run's own folder has the table, plot and metadata."""
    import json
    import time

    from daq_service.client import call

    if a.action in ("start", "show", "cancel") and not a.what:
        raise CliError(
            f"runs {a.action} needs "
            + ("a protocol (bench_i, bench_ii)" if a.action == "start" else "a run id (from 'runs list')")
        )
    if a.action == "list":
        for r in call(a.url, "GET", "/api/v1/experiments", a.token):
            print(
                f"{r['id']}  {r['protocol']:10s} {r['state']:11s} {r.get('steps_done', len(r.get('rows', [])))}/"
                f"{r.get('steps', '?')} steps  {r.get('error') or ''}"
            )
        return 0
    if a.action == "show":
        print(json.dumps(call(a.url, "GET", f"/api/v1/experiments/{a.what}", a.token), indent=1))
        return 0
    if a.action == "cancel":
        print(json.dumps(call(a.url, "POST", f"/api/v1/experiments/{a.what}/cancel", a.token)))
        return 0
    run = call(a.url, "POST", "/api/v1/experiments", a.token, {"protocol": a.what, "notes": a.notes})
    print(f"run {run['id']}: {run['protocol']}, {run['steps']} steps", file=sys.stderr)
    if a.no_wait:
        print(run["id"])
        return 0
    try:
        while run["state"] in ("ready", "running"):
            time.sleep(0.5)
            run = call(a.url, "GET", f"/api/v1/experiments/{run['id']}", a.token)
            waiting = run.get("waiting_for_step")
            print(
                f"\r{run['state']} {len(run['rows'])}/{run['steps']}"
                + (f": hang step {waiting + 1}'s weight, then confirm it" if waiting is not None else ""),
                end="",
                file=sys.stderr,
                flush=True,
            )
    except KeyboardInterrupt:
        call(a.url, "POST", f"/api/v1/experiments/{run['id']}/cancel", a.token)
        print(f"\nrun {run['id']} cancelled", file=sys.stderr)
        return 130
    print(file=sys.stderr)
    for r in run["rows"]:
        print(
            f"step {r['step']}: MF {r['mf_magnitude_n']:.3f} N, CF {r['cf_magnitude_n']:.3f} N, "
            f"error {_pct(r['force_error_pct'])} %"
        )
    print(f"{run['state']}{': ' + run['error'] if run.get('error') else ''}; folder: {run.get('folder')}")
    return 0 if run["state"] == "completed" else 1


def cmd_sim_load(a: argparse.Namespace) -> int:
    import json

    from daq_service.client import call

    if a.schedule and a.force:
        raise CliError("sim-load: give a force or --schedule, not both")
    if a.force and len(a.force) not in (2, 3):
        raise CliError(f"sim-load: expected FX FY [FZ] (2 or 3 numbers, N), got {len(a.force)}")
    if a.force or a.schedule:
        out = call(a.url, "POST", "/api/v1/sim/load", a.token, {"force": a.force or None})
    else:
        out = call(a.url, "GET", "/api/v1/sim/load", a.token)
    print(json.dumps(out))
    return 0


def cmd_calibrate(a: argparse.Namespace) -> int:
    import json

    from daq_service.client import call

    def need_session() -> str:
        if not a.session:
            raise CliError(f"calibrate {a.action} needs --session ID (from 'calibrate new')")
        return f"/api/v1/calibration/sessions/{a.session}"

    if a.action == "new":
        out = call(a.url, "POST", "/api/v1/calibration/sessions", a.token, {"kind": "mass"} if a.mass else None)
        if a.print_id:
            print(out["id"])
            return 0
    elif a.action == "point":
        # A mass session's point has no load; a force session's answers 422 without one (the service knows which).
        body: dict[str, Any] = {
            k: v
            for k, v in (
                ("applied_force", a.force),
                ("measured_displacement", a.displacement),
                ("applied_torque", a.torque),
            )
            if v is not None
        }
        body["samples"] = a.samples
        if a.implausible_ok:
            body["force"] = True
        out = call(a.url, "POST", need_session() + "/points", a.token, body)
    elif a.action == "mass":
        out = call(a.url, "GET", "/api/v1/calibration/mass", a.token)
    elif a.action == "mass-history":
        out = call(a.url, "GET", "/api/v1/calibration/mass/history", a.token)
    elif a.action == "mass-rollback":
        out = call(a.url, "POST", "/api/v1/calibration/mass/rollback", a.token)
    elif a.action == "fit":
        out = call(a.url, "POST", need_session() + "/fit", a.token, {"kind": a.kind})
    elif a.action == "apply":
        out = call(a.url, "POST", need_session() + "/apply", a.token)
    elif a.action == "show":
        out = call(a.url, "GET", "/api/v1/calibration", a.token)
    elif a.action == "history":
        out = call(a.url, "GET", "/api/v1/calibration/history", a.token)
    else:
        out = call(a.url, "POST", "/api/v1/calibration/rollback", a.token)
    print(json.dumps(out, indent=1))
    return 0


def cmd_replay(a: argparse.Namespace) -> int:
    from daq_service.offline import replay_file
    from daq_service.settings import load_settings

    if a.log.suffix.lower() == ".mcap":
        from daq_service.recording.replay import replay_recording

        out = replay_recording(a.log, a.output, a.mechanism, a.model, a.calibration)
        print(out.summary(), file=sys.stderr)
        return 0
    if a.mechanism is None:
        raise CliError(f"replay {a.log}: a python-can log needs --mechanism (the recording's mechanism)")
    if a.calibration is not None:
        raise CliError("--calibration goes with an MCAP recording (FILE.mcap), not a python-can log")
    channels = load_settings(a.config).channel or None if a.config else None
    n, counters = replay_file(a.log, a.mechanism, a.output, a.model or "exact", channels)
    print(f"{n} samples -> {a.output}; " + ", ".join(f"{k} {v}" for k, v in counters.items()), file=sys.stderr)
    return 0


def cmd_mechanisms(a: argparse.Namespace) -> int:
    from estimators.mechanism import load_mechanism, packaged_mechanisms

    for name, path in sorted(packaged_mechanisms().items()):
        m = load_mechanism(path)
        print(f"{name:16s} {m.model}  {'planar' if m.planar else 'spatial'}  {m.n_cables} cables  {path}")
    return 0


def cmd_analyze(a: argparse.Namespace) -> int:
    import json

    from estimators.mechanism import load_mechanism
    from estimators.stability import analyze, format_report

    mech = load_mechanism(a.mechanism)
    if a.load is not None and len(a.load) != mech.dim:
        raise CliError(f"--load takes {mech.dim} numbers for {mech.name}, got {len(a.load)}")
    st = analyze(mech, a.load)
    print(json.dumps(st.as_dict(), indent=2) if a.json else format_report(st))
    return 0


def cmd_reproduce(a: argparse.Namespace) -> int:
    from daq_service.reproduce import Scenario, reproduce

    def progress(done: int, total: int, scenario: Scenario, seconds: float) -> None:
        print(f"reproduce: {done}/{total} {scenario.name} done in {seconds:.1f} s", file=sys.stderr, flush=True)

    summary = reproduce(a.out, a.workers, progress)
    print(f"{len(summary['rows'])} rows in {summary['seconds']:.0f} s -> {a.out}/README.md", file=sys.stderr)
    return 0


def cmd_campaign(a: argparse.Namespace) -> int:
    import json

    from daq_service.tools.campaign import run_campaign, table

    if a.samples < 300:
        raise CliError(f"--samples {a.samples}: at least 300, so that each third holds a fault")
    if a.out is not None:
        a.out.mkdir(parents=True, exist_ok=True)
    logging.getLogger("daq_service.pipeline").setLevel(logging.CRITICAL)  # the faults are the point here
    outcomes = run_campaign(
        a.mechanism,
        a.samples,
        a.out,
        a.only,
        progress=None if a.json else lambda name: print(f"fault: {name}", file=sys.stderr),
    )
    print(json.dumps([o.as_dict() for o in outcomes], indent=1) if a.json else table(outcomes))
    return 0


def cmd_console(a: argparse.Namespace) -> int:
    from daq_service.console import run_console

    return run_console(a.connect or ["tcp/127.0.0.1:7447"], a.device, a.duration, a.mode)


def cmd_crtk(a: argparse.Namespace) -> int:
    import json

    from daq_service.tools.crtk_client import Client, circle, send

    # The configuration file's endpoints stand unless --connect is given; without either, the default.
    connect = a.connect or ([] if a.zenoh_config else ["tcp/127.0.0.1:7447"])
    client = Client(connect, a.device, a.zenoh_config, a.mode)
    try:
        if a.action == "status":
            state = client.latest("operating_state")
            if state is None:
                print(f"no operating_state from {a.device}: is it up, and may this console read it?", file=sys.stderr)
                return 2
            print(json.dumps(state))
            return 0
        if a.action == "state":
            return send(client, "state_command", {"command": a.what}, a.timeout)
        if a.action == "move-jp":
            return send(client, "move_jp", {"position": a.position}, a.timeout)
        if a.action == "circle":
            return circle(client, a.radius, a.hz, a.rate, a.duration)
        position, orientation = a.position, a.orientation or [0.0, 0.0, 0.0, 1.0]
        if a.relative:  # from P's goal (else where P is), A's orientation kept unless given
            now = client.latest("setpoint_cp") or client.latest("measured_cp")
            if now is None:
                raise CliError(f"crtk move-cp --relative: no setpoint_cp nor measured_cp from {a.device}: is it up?")
            position = [p + d for p, d in zip(now["position"], a.position, strict=True)]
            orientation = a.orientation or now.get("orientation", orientation)
        body = {"position": position, "orientation": orientation}
        return send(client, "move_cp", body, a.timeout)
    finally:
        client.close()


def cmd_soak(a: argparse.Namespace) -> int:
    import json

    from daq_service.soak import print_report, soak

    result = soak(a.duration, a.rate, a.sse_clients, a.rest_rps, a.encoding, a.serial_link, a.ros2)
    print(json.dumps(result, indent=1)) if a.json else print_report(result)
    return 0


def cmd_bench(a: argparse.Namespace) -> int:
    from daq_service.tools.benchmark import run_bench

    run_bench(a.seconds)
    return 0


COMMANDS = {
    "campaign": cmd_campaign,
    "run": cmd_run,
    "sim": cmd_sim,
    "estimate": cmd_estimate,
    "replay": cmd_replay,
    "experiment": cmd_experiment,
    "tare": cmd_tare,
    "sim-load": cmd_sim_load,
    "runs": cmd_runs,
    "calibrate": cmd_calibrate,
    "gravity": cmd_gravity,
    "mechanisms": cmd_mechanisms,
    "analyze": cmd_analyze,
    "reproduce": cmd_reproduce,
    "console": cmd_console,
    "crtk": cmd_crtk,
    "soak": cmd_soak,
    "bench": cmd_bench,
}


def main(argv: list[str] | None = None) -> int:
    """The command line; a Ctrl-C a command does not handle itself (while importing, starting)
    ends it with one line and 130, whatever it interrupted."""
    if threading.current_thread() is threading.main_thread():
        for s in (signal.SIGINT, signal.SIGTERM):
            signal.signal(s, _interrupted)
    try:
        return _main(argv)
    except KeyboardInterrupt as exc:
        signum = exc.signum if isinstance(exc, Interrupted) else signal.SIGINT
        print(f"\ndaq-service: interrupted ({signal.Signals(signum).name})", file=sys.stderr)
        return 128 + signum


def _main(argv: list[str] | None) -> int:
    from daq_service.bench.controller import Conflict, TareRefused
    from daq_service.client import ApiError
    from daq_service.settings import SettingsError
    from drivers.base import DriverError
    from estimators.mechanism import MechanismError

    a = parser().parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if a.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )
    logging.getLogger("daq_service.actuation.commands").setLevel(logging.INFO)  # who moved the motors, always
    try:
        return COMMANDS[a.command](a)
    except (
        CliError,
        MechanismError,
        DriverError,
        SettingsError,
        ApiError,
        Conflict,
        TareRefused,
        ValueError,
        OSError,
    ) as exc:
        message = _settings_message(exc) if isinstance(exc, ValidationError) else exc
        print(f"daq-service: error: {message}", file=sys.stderr)
        return 2


def _settings_message(exc: ValidationError) -> str:
    """One line. A setting that takes one value or a list fails in both shapes at once: say only
    what is wrong with the value in the shape it was given (not that it is not the other shape)."""
    errors = [
        (
            ".".join(
                str(p) for p in e["loc"] if not (isinstance(p, str) and ("[" in p or p.startswith("constrained")))
            ),
            e["msg"],
        )
        for e in exc.errors()
    ]
    shape = ("Input should be a valid list", "Input should be a valid number")
    kept = [(loc, msg) for loc, msg in errors if not msg.startswith(shape)] or errors
    return "; ".join(dict.fromkeys(f"setting '{loc}': {msg}" for loc, msg in kept))


if __name__ == "__main__":
    sys.exit(main())
