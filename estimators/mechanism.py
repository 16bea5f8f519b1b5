"""Mechanism files: TOML, in mm where a person writes them, SI once loaded.

A file gives the geometry of the mobile part A and the fixed part B, the cables between them and
their springs. At the nominal pose A's frame coincides with B's. The shared physics (a definition,
not code) is: cable i's tension is ``preload + k_eq * (l - l_nominal)``, never below zero, where l is
the anchor-to-exit distance; ``k_eq`` is spring and cable in series (assumption 3 of the paper).

Degrees of freedom: MM1 and MM2 move freely, 3 in the plane and 6 in space. MM3 ([12]) turns about a
revolute joint at O, which is A's and B's origin: one degree of freedom, the rotation about z. Its
optional ``load_direction`` (B frame) is the direction of the load at P, when the bench fixes it.

Optional: ``[amplification] vf, vd``, the paper's force and displacement amplification values
(Fig. 15), applied by the paper's estimator only.

Geometries that are singular where the estimator works are refused when loaded, cheaply, at the
nominal pose: a structure matrix Q (eq. 2) whose rows over the degrees of freedom (moments scaled by
the size L below) have a singular value under ``RANK_TOL`` (the cables cannot resist some motion of
A); and for MM3, a tip P within ``min_arm_m`` of O, or a ``load_direction`` whose lever about O,
(p_P x d)_z, is under ``min_arm_m`` (the moment balance about O cannot give the load; see
``estimators/mm3.py``). ``validate_tare`` repeats the checks at the unloaded balance, which costs a
solve and so is not done by the loader.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

MODELS = ("MM1", "MM2", "MM3")
MM = 1e-3
N_PER_MM = 1e3
# MM3's force is its moment about O over a lever arm (estimators/mm3.py): the smallest arm accepted,
# as a fraction of the mechanism's size L (``Mechanism.size_m``, the rms distance of the anchors from
# A's origin, the arm through which the cables sense that moment). The force's sigma grows as L / arm
# over a spring's own k x noise, and an error e in the geometry of P or of the load's direction, which
# no sigma shows, is a relative error e / arm of the force: at 1e-2 L the first is at most 100x and
# the second 1 % for a geometry good to 1e-4 L (2 um on mm3_planar). Below it, the reading is refused.
MIN_ARM_FRACTION = 1e-2
# Q over the degrees of freedom, moment rows divided by L, is dimensionless with singular values of
# order 1 (0.09-2 in the packaged files). One below 1e-6 is zero to the file's own precision (4
# decimals of a mm on a ~20 mm mechanism is 5e-6): Q is rank-deficient for its degrees of freedom.
RANK_TOL = 1e-6


class MechanismError(ValueError):
    """A mechanism file that cannot be used; the message names the file, the key and the fault."""


@dataclass(frozen=True)
class Motor:
    """The motor that drives one cable (the actuated mode, the paper's Fig. 16), in SI: the cable
    winds on a drum of ``pulley_radius_m`` turned by the motor through ``gear_ratio`` (motor turns
    per drum turn); a positive angle pays cable out. With a spring in series (sensitive-actuated) the
    springs still measure each cable's tension."""

    pulley_radius_m: float
    gear_ratio: float
    angle_min_rad: float
    angle_max_rad: float
    speed_max_rad_s: float
    torque_max_nm: float
    spring_in_series: bool


class VectorError(ValueError):
    """A vector with the wrong number of components for the mechanism it is given for."""


@dataclass(frozen=True)
class Mechanism:
    """A cable-driven mechanism in SI units (m, N, N/m, kg)."""

    name: str
    model: str
    planar: bool
    mass_kg: float
    com: np.ndarray  # A frame
    point_p: np.ndarray  # A frame, where the external load acts
    gravity: np.ndarray  # B frame
    cable_names: tuple[str, ...]
    fixed: np.ndarray  # (n, d) exit points on B, B frame
    mobile: np.ndarray  # (n, d) anchors on A, A frame
    k_spring: np.ndarray  # (n,) N/m
    k_cable: np.ndarray  # (n,) N/m, inf for an inextensible cable
    preload: np.ndarray  # (n,) N
    source: str = "<memory>"
    vf: float | None = None
    vd: float | None = None
    load_direction: np.ndarray | None = None
    frame_id: str = "B"  # the base frame's name in ROS 2 headers (and tf): the file's ``frame_id``
    extra: dict[str, Any] = field(default_factory=dict)
    motors: tuple[Motor, ...] | None = None  # one per cable, in cable order; None: sensing only
    tension_range_n: tuple[float, float] | None = None  # [actuation] tension_min_n, tension_max_n

    @property
    def dim(self) -> int:
        return 2 if self.planar else 3

    def vector3(self, v: Sequence[float], what: str) -> list[float]:
        """A vector given for this mechanism (a load, a displacement), as x, y, z: a planar one takes
        (x, y), or (x, y, 0); a spatial one (x, y, z) only. Anything else is a ``VectorError`` saying
        what to give: a short vector is never padded with zeros on a spatial mechanism."""
        values = [float(x) for x in v]
        if self.planar and len(values) == 2:
            return [*values, 0.0]
        if len(values) == 3 and (not self.planar or values[2] == 0.0):
            return values
        kind = "planar" if self.planar else "spatial"
        need = "2 numbers (x, y), or 3 with z = 0" if self.planar else "3 numbers (x, y, z)"
        raise VectorError(f"{what} {values}: {self.name} is {kind}, give {need}")

    @property
    def dof(self) -> int:
        return len(self.dofs)

    @property
    def dofs(self) -> tuple[int, ...]:
        """Which of the twist's components (vx vy vz wx wy wz) move: MM3 turns about z at O only."""
        if self.model == "MM3":
            return (5,)
        return (0, 1, 5) if self.planar else (0, 1, 2, 3, 4, 5)

    @property
    def n_cables(self) -> int:
        return len(self.cable_names)

    @property
    def k_eq(self) -> np.ndarray:
        """Spring and cable in series: k_s k_c / (k_s + k_c); the spring alone when inextensible."""
        ks, kc = self.k_spring, self.k_cable
        with np.errstate(invalid="ignore"):
            series = ks * kc / (ks + kc)
        return np.where(np.isinf(kc), ks, series)

    @property
    def l_nominal(self) -> np.ndarray:
        return np.linalg.norm(self.fixed - self.mobile, axis=1)

    @property
    def size_m(self) -> float:
        """The mechanism's size L: the rms distance of the anchors from A's origin (that of the exits
        if every anchor sits at the origin), the length scale of ``estimators/stability.py``."""
        for points in (self.mobile, self.fixed):
            size = float(np.sqrt(np.mean(np.sum(points**2, axis=1))))
            if size > 0:
                return size
        return 1.0

    @property
    def min_arm_m(self) -> float:
        """MM3's smallest usable lever arm of the load at P about O: ``MIN_ARM_FRACTION`` of L."""
        return MIN_ARM_FRACTION * self.size_m


def packaged_mechanisms() -> dict[str, Path]:
    """Name -> path of every mechanism file shipped in ``estimators/mechanisms``."""
    folder = resources.files("estimators") / "mechanisms"
    return {Path(str(p)).stem: Path(str(p)) for p in folder.iterdir() if str(p).endswith(".toml")}


def load_mechanism(name_or_path: str | Path) -> Mechanism:
    """Load a packaged mechanism by name, or any mechanism file by path."""
    packaged = packaged_mechanisms()
    key = str(name_or_path)
    if key in packaged:
        path = packaged[key]
    else:
        path = Path(key)
        if not path.is_file():
            known = ", ".join(sorted(packaged))
            raise MechanismError(f"{key}: no such mechanism file, nor a packaged mechanism ({known})")
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise MechanismError(f"{path}: not valid TOML: {exc}") from exc
    except OSError as exc:
        raise MechanismError(f"{path}: cannot be read: {exc.strerror}") from exc
    return parse_mechanism(doc, source=str(path))


def parse_mechanism(doc: dict[str, Any], source: str = "<memory>") -> Mechanism:
    """Validate a parsed mechanism document and convert it to SI."""
    r = _Reader(doc, source)
    name = r.string("name")
    model = r.string("model")
    if model not in MODELS:
        r.fail("model", f"must be one of {', '.join(MODELS)}, got {model!r}")
    planar = r.boolean("planar")
    dim = 2 if planar else 3
    mass = r.number("mass_kg", minimum=0.0)
    com = r.vector("com_mm", dim) * MM
    point_p = r.vector("point_p_mm", dim) * MM
    gravity = r.vector("gravity", dim)
    cables = doc.get("cable")
    if not isinstance(cables, list) or not cables:
        r.fail("cable", "missing: give at least one [[cable]] table")
    names, fixed, mobile, ks, kc, pre = [], [], [], [], [], []
    motors: list[Motor] = []
    for i, table in enumerate(cables):
        c = _Reader(table, source, prefix=f"cable[{i}].")
        if not isinstance(table, dict):
            c.fail("", "must be a table")
        if "motor" in table:
            motors.append(_motor(table["motor"], source, f"cable[{i}].motor."))
        names.append(c.string("name"))
        fixed.append(c.vector("fixed_mm", dim) * MM)
        mobile.append(c.vector("mobile_mm", dim) * MM)
        ks.append(c.number("k_spring_n_per_mm", positive=True) * N_PER_MM)
        kc.append(c.number("k_cable_n_per_mm", positive=True) * N_PER_MM if "k_cable_n_per_mm" in table else math.inf)
        pre.append(c.number("preload_n", minimum=0.0))
        if np.linalg.norm(fixed[-1] - mobile[-1]) < 1e-9:
            c.fail("mobile_mm", "coincides with fixed_mm: the cable has no length at the nominal pose")
    if len(set(names)) != len(names):
        r.fail("cable", f"cable names must be unique, got {names}")
    if model == "MM3" and not planar:
        r.fail("planar", "MM3 is planar (a revolute joint at O and two cables); set planar = true")
    dof = 1 if model == "MM3" else (3 if planar else 6)
    if len(names) <= dof:
        r.fail("cable", f"{len(names)} cables cannot hold {dof} degrees of freedom in tension; give at least {dof + 1}")
    vf = vd = None
    if "amplification" in doc:
        amp = doc["amplification"]
        a = _Reader(amp, source, prefix="amplification.")
        if not isinstance(amp, dict):
            r.fail("amplification", "must be a table with vf and vd")
        vf = a.number("vf", positive=True) if "vf" in amp else None
        vd = a.number("vd", positive=True) if "vd" in amp else None
    load_direction = None
    if "load_direction" in doc:
        if model != "MM3":
            r.fail("load_direction", "only MM3 takes a load direction (its cables sense one moment)")
        load_direction = r.vector("load_direction", dim)
        if not np.linalg.norm(load_direction) > 0:
            r.fail("load_direction", "must not be zero")
        load_direction = load_direction / np.linalg.norm(load_direction)
    if motors and len(motors) != len(names):
        r.fail("cable", f"{len(motors)} of {len(names)} cables have a [cable.motor]: give every cable a motor, or none")
    tension_range = None
    if "actuation" in doc or motors:
        act = doc.get("actuation")
        if not motors:
            r.fail("actuation", "the cables have no [cable.motor]: an [actuation] table goes with motors")
        if not isinstance(act, dict):
            r.fail("actuation", "missing: motors need [actuation] tension_min_n and tension_max_n (N)")
        a = _Reader(act, source, prefix="actuation.")
        low, high = a.number("tension_min_n", minimum=0.0), a.number("tension_max_n", positive=True)
        if not low < high:
            a.fail("tension_max_n", f"{high} N is not above tension_min_n, {low} N")
        tension_range = (low, high)
    frame_id = r.string("frame_id") if "frame_id" in doc else "B"
    if not all(c.isalnum() or c in "_/" for c in frame_id):
        r.fail("frame_id", f"{frame_id!r}: a ROS frame name has letters, digits, _ and / only")
    extra = {k: v for k, v in doc.items() if k not in _KNOWN}
    mech = Mechanism(
        name=name,
        model=model,
        planar=planar,
        mass_kg=mass,
        com=com,
        point_p=point_p,
        gravity=gravity,
        cable_names=tuple(names),
        fixed=np.array(fixed),
        mobile=np.array(mobile),
        k_spring=np.array(ks),
        k_cable=np.array(kc),
        preload=np.array(pre),
        source=source,
        vf=vf,
        vd=vd,
        load_direction=load_direction,
        frame_id=frame_id,
        extra=extra,
        motors=tuple(motors) if motors else None,
        tension_range_n=tension_range,
    )
    if model == "MM1" and "pulley_radius_mm" in doc:
        radius = r.number("pulley_radius_mm", minimum=0.0) * MM
        shortest = int(np.argmin(mech.l_nominal))
        if not radius < mech.l_nominal[shortest]:
            r.fail(
                "pulley_radius_mm",
                f"{radius / MM:g} mm is not less than the "
                f"{mech.l_nominal[shortest] / MM:.4g} mm of cable '{names[shortest]}' from anchor to pulley: MM1's "
                "closed form needs a tangent length a_10 >= R (eq. 11-16); give the radius in mm, or move that "
                "exit point",
            )
    _check_geometry(mech, np.zeros(3), np.eye(3), "the nominal pose")
    return mech


def validate_tare(mech: Mechanism) -> tuple[np.ndarray, np.ndarray]:
    """The loader's checks repeated at the unloaded balance under gravity (a solve: not done when
    loading); returns that balance (p, S), as ``estimators.statics.solve_unloaded_balance`` does."""
    from estimators.statics import Model, solve_unloaded_balance

    p, S = solve_unloaded_balance(Model(mech))
    _check_geometry(mech, p, S, "the unloaded balance")
    return p, S


def _check_geometry(mech: Mechanism, p: np.ndarray, S: np.ndarray, where: str) -> None:
    """Refuses a pose (3-D p and S) at which Q is rank-deficient for the degrees of freedom, or MM3's
    lever arm of the load about O is under ``min_arm_m``."""
    r = _Reader({}, mech.source)

    def pad(v: np.ndarray) -> np.ndarray:
        return np.concatenate([v, np.zeros((*v.shape[:-1], 3 - v.shape[-1]))], -1)

    anchors = pad(mech.mobile) @ S.T
    lines = pad(mech.fixed) - p - anchors
    unit = lines / np.linalg.norm(lines, axis=1)[:, None]
    Q = np.vstack([unit.T, np.cross(anchors, unit).T / mech.size_m])[list(mech.dofs)]
    smallest = float(np.linalg.svd(Q, compute_uv=False).min())
    if not smallest >= RANK_TOL:
        rank = int(np.sum(np.linalg.svd(Q, compute_uv=False) >= RANK_TOL))
        fix = (
            "move anchors (mobile_mm) or exits (fixed_mm) so that not every cable line passes through O"
            if mech.model == "MM3"
            else "move anchors (mobile_mm) or exits (fixed_mm) so that the cable lines are neither all "
            "parallel nor all through one point"
        )
        r.fail(
            "cable",
            f"the structure matrix Q has rank {rank} for {mech.dof} degree(s) of freedom at {where} "
            f"(smallest singular value {smallest:.1e}, moments scaled by {mech.size_m / MM:.4g} mm): the "
            f"cables cannot resist every motion of A; {fix}",
        )
    if mech.model != "MM3":
        return
    tip = S @ pad(mech.point_p)
    arm, least = float(np.hypot(tip[0], tip[1])), mech.min_arm_m
    if not arm >= least:
        r.fail(
            "point_p_mm",
            f"P is {arm / MM:.3g} mm from the joint O at {where}, within the {least / MM:.3g} mm "
            f"lever arm MM3's moment balance needs ({MIN_ARM_FRACTION:g} of the size {mech.size_m / MM:.4g} mm):"
            " the moment about O cannot give the load at P; put P farther from O",
        )
    if mech.load_direction is not None:
        d = mech.load_direction
        lever = abs(float(tip[0] * d[1] - tip[1] * d[0]))
        if not lever >= least:
            r.fail(
                "load_direction",
                f"{d.round(6).tolist()} is parallel to OP at {where} (lever arm "
                f"{lever / MM:.3g} mm, under the {least / MM:.3g} mm MM3's moment balance needs): a load "
                "along OP has no moment about O; give the bench's direction across OP, or remove the key",
            )


def _motor(table: Any, source: str, prefix: str) -> Motor:
    """One cable's [cable.motor] table (radius in mm, as a person writes it), in SI."""
    m = _Reader(table, source, prefix=prefix)
    if not isinstance(table, dict):
        m.fail("", "must be a table: pulley_radius_mm, gear_ratio, angle_min_rad, angle_max_rad, ...")
    low, high = m.number("angle_min_rad"), m.number("angle_max_rad")
    if not low < high:
        m.fail("angle_max_rad", f"{high} rad is not above angle_min_rad, {low} rad")
    return Motor(
        m.number("pulley_radius_mm", positive=True) * MM,
        m.number("gear_ratio", positive=True) if "gear_ratio" in table else 1.0,
        low,
        high,
        m.number("speed_max_rad_s", positive=True),
        m.number("torque_max_nm", positive=True),
        m.boolean("spring_in_series") if "spring_in_series" in table else True,
    )


_KNOWN = {
    "actuation",
    "name",
    "model",
    "planar",
    "mass_kg",
    "com_mm",
    "point_p_mm",
    "gravity",
    "cable",
    "amplification",
    "load_direction",
    "frame_id",
}


class _Reader:
    def __init__(self, doc: Any, source: str, prefix: str = "") -> None:
        self.doc, self.source, self.prefix = doc, source, prefix

    def fail(self, key: str, why: str) -> NoReturn:
        raise MechanismError(f"{self.source}: key '{self.prefix}{key}': {why}")

    def _get(self, key: str) -> Any:
        if key not in self.doc:
            self.fail(key, "missing")
        return self.doc[key]

    def string(self, key: str) -> str:
        v = self._get(key)
        if not isinstance(v, str) or not v:
            self.fail(key, f"expected a non-empty string, got {v!r}")
        return v

    def boolean(self, key: str) -> bool:
        v = self._get(key)
        if not isinstance(v, bool):
            self.fail(key, f"expected true or false, got {v!r}")
        return v

    def number(self, key: str, minimum: float | None = None, positive: bool = False) -> float:
        v = self._get(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            self.fail(key, f"expected a finite number, got {v!r}")
        if positive and v <= 0:
            self.fail(key, f"must be positive, got {v}")
        if minimum is not None and v < minimum:
            self.fail(key, f"must be at least {minimum}, got {v}")
        return float(v)

    def vector(self, key: str, dim: int) -> np.ndarray:
        v = self._get(key)
        ok = isinstance(v, list) and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)
        if not ok or len(v) != dim:
            kind = "planar" if dim == 2 else "spatial"
            self.fail(key, f"expected {dim} numbers for a {kind} mechanism, got {v!r}")
        return np.array(v, dtype=float)
