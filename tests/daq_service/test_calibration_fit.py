"""The calibration fit: leave-one-out residuals, the matrix refused where the points do not
determine it, torque, sigma through the correction, old files, implausible points."""

from __future__ import annotations

import json
import tomllib
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

from daq_service.bench.calibration import (
    MAX_CONDITION,
    Calibration,
    CalibrationError,
    Fit,
    Point,
    fit_points,
    implausible,
    point_from_readings,
)
from daq_service.pipeline import Pipeline
from daq_service.reading import Reading
from drivers.base import Sample, Status
from estimators import Estimator, load_mechanism
from simulated_hw import BenchPhysics
from simulated_hw.bench import SimulatedBench
from simulated_hw.schedule import make_schedule

MECH = load_mechanism("mm2_bench_ii")
PROTOCOL = Path(__file__).parents[2] / "daq_service" / "bench" / "protocols" / "bench_ii.toml"
ISSUE_APPLIED, ISSUE_ESTIMATED = [0.0, 0.0, -2.0], [-0.47, 1.74, -3.86]  # no load hung: the last one still on


def point(applied, estimated, **kw) -> Point:
    return Point(list(map(float, applied)), list(map(float, estimated)), [0.0] * 3, [0.0] * 3, 100, **kw)


class Rig:
    """Simulated bench II with springs 10 % stiffer than the file (the model error to calibrate),
    1 um sensor noise, tared; the estimator declares the stiffness uncertainty (else heavy loads
    are invalid). ``readings`` are the loop's readings under a load, uncalibrated."""

    def __init__(self) -> None:
        self.bench = SimulatedBench(MECH, make_schedule("none", False, 0.0), 1000.0, 1e-6, seed=7, stiffness_scale=1.1)
        self.est = Estimator(MECH, stiffness_uncertainty=0.1)
        self.tare = np.mean([self.bench.measure()[2] for _ in range(500)], axis=0)

    def readings(self, load, n: int = 300) -> list[Reading]:
        self.bench.set_load(np.asarray(load, float))
        self.est.reset()
        out = []
        for _ in range(n):
            seq, t, stretch = self.bench.measure()
            e = self.est.update(stretch - self.tare)
            out.append(Reading(Sample(seq, t, t, t, stretch, Status(0)), e, e.valid, e.reason))
        valid = [r for r in out if r.valid]
        assert len(valid) > 0.95 * n, out[0].reason
        return valid


@pytest.fixture(scope="module")
def rig():
    return Rig()


@pytest.fixture(scope="module")
def simulated_points(rig):
    """Bench II's seven protocol loads (turning directions, 3.25-9.57 N) and a lateral one."""
    loads = [s["force"] for s in tomllib.loads(PROTOCOL.read_text())["step"]] + [[3.0, 0.0, -2.0]]
    return [point_from_readings(f, rig.readings(f)) for f in loads]


def test_leave_one_out_residuals_of_a_simulated_fit_are_above_zero_and_above_the_in_sample_ones(rig, simulated_points):
    fit = fit_points(simulated_points, MECH.dim)
    assert fit.kind == "matrix" and fit.condition is not None and fit.condition <= MAX_CONDITION
    loo, in_sample = np.array(fit.residual_rms_n), np.array(fit.fit_residual_rms_n)
    assert np.all(loo > 0) and np.all(loo > in_sample)
    assert np.all(np.array(fit.residual_max_n) >= loo)
    # What the leave-one-out residual promises holds for a load not among the points.
    check = np.array([1.2, -0.8, -5.0])
    p = point_from_readings(check, rig.readings(check))
    corrected = fit.correct(np.array(p.estimated_force), np.zeros(3), np.zeros(3), None, None)[0]
    assert np.linalg.norm(corrected - check) < 3 * np.linalg.norm(loo)
    assert np.linalg.norm(corrected - check) < 0.25 * np.linalg.norm(np.array(p.estimated_force) - check)
    json.dumps(asdict(fit), allow_nan=False)  # JSON-safe as it is saved and served


def test_a_point_from_readings_averages_the_uncalibrated_estimate_with_its_sigma(rig, simulated_points):
    p = simulated_points[0]
    assert p.samples > 285 and p.applied_force == [1.3735, 0.0, -2.9455]
    assert (
        0.03 < np.linalg.norm(np.subtract(p.estimated_force, p.applied_force)) / np.linalg.norm(p.applied_force) < 0.1
    )
    assert all(0 < s < 0.05 for s in p.spread_force)  # the noise over the window
    assert p.sigma_force is not None and all(s > 0.05 for s in p.sigma_force)  # widened by the declared uncertainty
    assert p.estimated_torque is not None and p.sigma_torque is not None and p.applied_torque is None
    assert all(implausible(q) is None for q in simulated_points)  # a 10 % stiffness error is plausible


def collinear(rng, lateral_x=0.5, lateral_y=0.03):
    """Weights hung under gravity: all along -z, the hangers a little off (more along x than y)."""
    loads = [[rng.normal(0, lateral_x), rng.normal(0, lateral_y), -m] for m in (3.25, 4.26, 5.27, 6.46, 7.48, 8.49)]
    return [point(f, 0.95 * np.array(f) + rng.normal(0, 0.003, 3)) for f in loads]


def test_collinear_loads_refuse_a_matrix_naming_the_direction_and_auto_falls_back_to_a_gain():
    points = collinear(np.random.default_rng(3))
    with pytest.raises(CalibrationError) as refused:
        fit_points(points, 3, "matrix")
    message = str(refused.value)
    assert message.startswith("the points' loads barely vary along y (")
    assert f"> {MAX_CONDITION:g}; hang loads along it for a matrix fit, or fit a gain" in message
    assert "\n" not in message and " x (" not in message and " z (" not in message
    fit = fit_points(points, 3)
    assert fit.kind == "gain" and fit.vf == pytest.approx(1 / 0.95, rel=1e-3)
    assert fit.condition > MAX_CONDITION
    assert f"gain, not a matrix: {message}" in fit.notes
    assert all(v is not None and v > 0 for v in fit.residual_rms_n)


def test_dim_plus_one_points_are_refused_for_a_matrix_that_would_interpolate_them():
    rng = np.random.default_rng(4)
    E = rng.normal(0, 3, (4, 3))
    points = [point(1.05 * e + 0.01 * rng.normal(size=3), e) for e in E]
    with pytest.raises(CalibrationError, match=r"^4 points: a matrix needs at least 5 \(dim \+ 2\)$"):
        fit_points(points, 3, "matrix")
    fit = fit_points(points, 3)
    assert fit.kind == "gain" and "gain, not a matrix: 4 points: a matrix needs at least 5 (dim + 2)" in fit.notes
    planar = [point([*e[:2], 0.0], [*e[:2], 0.0]) for e in E[:3]]
    with pytest.raises(CalibrationError, match=r"^3 points: a matrix needs at least 4 \(dim \+ 2\)$"):
        fit_points(planar, 2, "matrix")


def test_a_known_matrix_is_recovered_from_exact_points_and_corrects_them():
    rng = np.random.default_rng(5)
    C = np.array([[1.08, 0.04, -0.02], [0.03, 0.93, 0.05], [-0.01, 0.02, 1.11]])
    b = np.array([0.1, -0.2, 0.05])
    E = rng.normal(0, 4, (7, 3))
    fit = fit_points([point(C @ e + b, e) for e in E], 3, "matrix")
    np.testing.assert_allclose(fit.matrix, C, atol=1e-12)
    np.testing.assert_allclose(fit.bias, b, atol=1e-12)
    assert max(fit.residual_max_n) < 1e-12 and fit.vf is None and fit.condition < MAX_CONDITION
    force = fit.correct(E[0], np.zeros(3), np.zeros(3), None, None)[0]
    np.testing.assert_allclose(force, C @ E[0] + b, atol=1e-12)


def test_a_gain_from_one_point_has_no_leave_one_out_residual_and_stays_json_safe():
    fit = fit_points([point([0, 0, -5], [0, 0, -4.75])], 3)
    assert fit.kind == "gain" and fit.vf == pytest.approx(5 / 4.75)
    assert fit.residual_rms_n == [None] * 3 and fit.residual_max_n == [None] * 3
    assert fit.fit_residual_rms_n == pytest.approx([0, 0, 0], abs=1e-12)
    assert "1 point: no leave-one-out residuals (they need 2)" in fit.notes
    json.dumps(asdict(fit), allow_nan=False)


def test_torque_is_corrected_with_a_known_answer_when_points_carry_an_applied_torque():
    rng = np.random.default_rng(6)
    D = np.array([[1.1, 0.02, 0.0], [-0.03, 0.96, 0.01], [0.0, 0.04, 1.05]])
    c = np.array([0.002, -0.001, 0.0005])
    points = []
    for _ in range(6):
        f, t = rng.normal(0, 3, 3), rng.normal(0, 0.05, 3)
        points.append(point(1.05 * f, f, applied_torque=(D @ t + c).tolist(), estimated_torque=t.tolist()))
    fit = fit_points(points, 3)
    assert fit.torque_kind == "matrix"
    np.testing.assert_allclose(fit.torque_matrix, D, atol=1e-12)
    np.testing.assert_allclose(fit.torque_bias, c, atol=1e-12)
    assert max(fit.torque_residual_rms_nm) < 1e-12 and fit.torque_condition is not None
    t = np.array(points[0].estimated_torque)
    np.testing.assert_allclose(fit.correct(np.zeros(3), t, np.zeros(3), None, None)[1], D @ t + c, atol=1e-12)
    # Planar: only z is a torque axis, the rest stays as it is.
    planar = [
        point(
            [*p.applied_force[:2], 0],
            [*p.estimated_force[:2], 0],
            applied_torque=[0, 0, 1.2 * tz],
            estimated_torque=[0, 0, tz],
        )
        for p, tz in zip(points, rng.normal(0, 0.05, 6), strict=True)
    ]
    fit = fit_points(planar, 2)
    np.testing.assert_allclose(fit.torque_matrix, np.diag([1.0, 1.0, 1.2]), atol=1e-12)
    # Only some points carry a torque: fitted on those, and said.
    points[5].applied_torque = None
    fit = fit_points(points, 3)
    assert (
        fit.torque_kind == "matrix" and "torque fitted on the 5 of 6 points that carry an applied torque" in fit.notes
    )
    np.testing.assert_allclose(fit.torque_matrix, D, atol=1e-12)


def test_without_an_applied_torque_the_torque_is_not_corrected_and_the_fit_says_so(simulated_points):
    fit = fit_points(simulated_points, MECH.dim)
    assert fit.torque_kind is None and fit.torque_matrix == np.eye(3).tolist() and fit.torque_bias == [0.0] * 3
    assert "torque not corrected: no point carries an applied torque" in fit.notes


def test_sigma_goes_through_the_correction():
    fit = Fit(
        "matrix",
        np.diag([2.0, 1.0, 1.0]).tolist(),
        [0.0] * 3,
        None,
        None,
        [0.0] * 3,
        [0.0] * 3,
        torque_matrix=[[1.0, 1.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.5]],
    )
    _, _, _, sf, st = fit.correct(
        np.zeros(3), np.zeros(3), np.zeros(3), np.array([0.1, 0.2, 0.3]), np.array([0.03, 0.04, 0.02])
    )
    np.testing.assert_allclose(sf, [0.2, 0.2, 0.3], rtol=1e-12)  # C = diag(2, 1, 1) doubles sigma_x
    np.testing.assert_allclose(st, [0.05, 0.04, 0.01], rtol=1e-12)  # sqrt(0.03^2 + 0.04^2) for a sum
    _, _, _, sf, st = fit.correct(np.zeros(3), np.zeros(3), np.zeros(3), np.full(3, np.nan), None)
    assert np.all(np.isnan(sf)) and st is None  # an invalid estimate's sigma stays undefined


def test_the_pipeline_reads_out_the_corrected_force_torque_and_sigma():
    pipe = Pipeline(None, Estimator(MECH))
    pipe.correction = Fit(
        "gain",
        (2.0 * np.eye(3)).tolist(),
        [0.0] * 3,
        2.0,
        0.5,
        [0.0] * 3,
        [0.0] * 3,
        torque_kind="gain",
        torque_matrix=(3.0 * np.eye(3)).tolist(),
    )
    stretch = BenchPhysics(MECH).balance(np.array([1.0, 0.0, -3.0])).spring_stretch
    r = pipe.process(Sample(0, 0.0, 0.0, 0.0, stretch, Status(0)))
    e = r.estimate
    assert r.valid, r.reason
    np.testing.assert_allclose(r.force, 2 * e.force)
    np.testing.assert_allclose(r.torque, 3 * e.torque)
    np.testing.assert_allclose(r.displacement, 0.5 * e.displacement)
    np.testing.assert_allclose(r.sigma_force, 2 * e.sigma_force)
    np.testing.assert_allclose(r.sigma_torque, 3 * e.sigma_torque)
    d = r.as_dict()
    assert d["torque"] == pytest.approx((3 * e.torque).tolist()) and d["torque_uncalibrated"] == e.torque.tolist()
    assert d["sigma_force"] == pytest.approx((2 * e.sigma_force).tolist())
    assert d["sigma_force_uncalibrated"] == e.sigma_force.tolist()
    assert r.measured_cf()["torque"] == pytest.approx((3 * e.torque).tolist())
    plain = Reading(r.sample, e, True, "")  # no calibration: the estimate's own
    assert plain.torque is e.torque and plain.sigma_force is e.sigma_force and plain.sigma_torque is e.sigma_torque


def test_a_calibration_written_before_these_fields_still_loads(tmp_path):
    """Through the service's own loading (schema, migration, then in use), not a helper beside it."""
    from daq_service.bench.controller import BenchController
    from daq_service.pipeline import Pipeline
    from drivers.sim import SimDriver
    from estimators import Estimator, load_mechanism

    old = {
        "id": "0123456789ab",
        "mechanism": "mm2_bench_ii",
        "software_version": "0.1.0",
        "created_at": "2026-01-01T00:00:00+00:00",
        "applied_at": "2026-01-01T00:10:00+00:00",
        "points": [
            {
                "applied_force": [0.0, 0.0, -5.0],
                "estimated_force": [0.0, 0.0, -4.8],
                "spread_force": [0.003, 0.008, 0.003],
                "estimated_displacement": [0.0, 0.0, -0.001],
                "samples": 300,
                "measured_displacement": None,
                "taken_at": "2026-01-01T00:05:00+00:00",
            }
        ],
        "fit": {
            "kind": "gain",
            "matrix": (1.0417 * np.eye(3)).tolist(),
            "bias": [0.0, 0.0, 0.0],
            "vf": 1.0417,
            "vd": None,
            "residual_rms_n": [0.0, 0.0, 0.0],
            "residual_max_n": [0.0, 0.0, 0.0],
        },
    }
    folder = tmp_path / "bench" / "mm2_bench_ii" / "calibrations"
    folder.mkdir(parents=True)
    (folder / "0123456789ab.json").write_text(json.dumps(old))
    (folder / "active.json").write_text(json.dumps({"applied": ["0123456789ab"]}))
    mech = load_mechanism("mm2_bench_ii")
    pipe = Pipeline(SimDriver(mech, 1000.0, "none"), Estimator(mech))
    bench = BenchController(tmp_path, "bench", pipe)
    assert bench.warnings == []
    cal = bench.active()
    assert pipe.correction is cal.fit
    assert cal.points[0].applied_torque is None and cal.points[0].sigma_force is None
    fit = cal.fit
    assert fit.vf == 1.0417 and fit.torque_matrix == np.eye(3).tolist()
    # Its residuals were in-sample: so labelled, not passed off as leave-one-out.
    assert fit.fit_residual_rms_n == [0.0, 0.0, 0.0] and fit.residual_rms_n == [None] * 3
    assert any("before leave-one-out" in n for n in fit.notes)
    force, torque, *_ = fit.correct(np.array([0, 0, -4.8]), np.array([0.01, 0, 0]), np.zeros(3), None, None)
    assert force[2] == pytest.approx(-5.0, abs=1e-3) and torque.tolist() == [0.01, 0, 0]
    again = Calibration.from_dict(json.loads(json.dumps(cal.as_dict())))
    assert again.fit == fit and again.points == cal.points


def test_the_issue_point_is_implausible_and_a_ten_percent_error_is_not(rig):
    why = implausible(point(ISSUE_APPLIED, ISSUE_ESTIMATED))
    assert why is not None
    assert "(-0.470, +1.740, -3.860) N" in why and "(+0.000, +0.000, -2.000) N" in why
    assert why.endswith(
        'hang the load, or add the point anyway ("force": true, or daq-service calibrate point --implausible-ok)'
    )
    # With the estimator's own sigma there (springs 10 % off, declared): still refused.
    sigma = point_from_readings(ISSUE_APPLIED, rig.readings(ISSUE_ESTIMATED)).sigma_force
    assert implausible(point(ISSUE_APPLIED, ISSUE_ESTIMATED, sigma_force=sigma)) is not None
    assert implausible(point([2.0, 1.0, -9.57], [1.8, 0.9, -8.613])) is None  # 10 % low
    assert implausible(point([0.0, 0.0, -5.0], [0.0, 0.0, 0.0])) is not None  # nothing hung
    assert implausible(point([0.0, 0.0, 0.0], [0.1, 0.0, -0.1])) is None  # under the 0.2 N floor
