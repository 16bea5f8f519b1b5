"""The mass calibration's fit against the simulator's truth: A 20 % heavier than its file and its
centre of mass 1 mm off, read at poses of the base turned +-90 deg, with and without sensor noise;
the fit applied; and every refusal."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from daq_service.bench.mass import (
    MassCalibrationError,
    MassFit,
    MassPoint,
    estimator_for,
    fit_mass,
    point_from,
)
from estimators.estimator import Estimator
from estimators.mechanism import Mechanism, load_mechanism
from simulated_hw.physics import BenchPhysics

G = 9.80665
SAMPLES, NOISE_M = 1000, 1e-6  # per point; 1 sigma per sample and cable
SPATIAL_TURNS = {  # B turned in the world, whose gravity is -z
    "upright": Rotation.identity(),
    "+90 x": Rotation.from_euler("x", 90, degrees=True),
    "-90 x": Rotation.from_euler("x", -90, degrees=True),
    "+90 y": Rotation.from_euler("y", 90, degrees=True),
    "-90 y": Rotation.from_euler("y", -90, degrees=True),
}
PLANAR_TURNS = {f"{a:+d} z": Rotation.from_euler("z", a, degrees=True) for a in (0, 90, -90, 180)}  # plane upright


def gravity_in_b(mech: Mechanism, turn: Rotation) -> np.ndarray:
    """World gravity seen in B: -z for a spatial mechanism; a planar one stands upright (the file's -y
    is down) and turns about its plane's normal."""
    down = [0.0, -G, 0.0] if mech.planar else [0.0, 0.0, -G]
    return turn.inv().apply(down)


class Bench:
    """The true instrument: the file's mechanism with A 20 % heavier and its centre of mass moved by
    ``offset_m``, tared at ``tare``; ``point`` averages a window of noisy samples at a pose."""

    def __init__(self, mech: Mechanism, offset_m: np.ndarray, tare: Rotation) -> None:
        self.mech = mech
        self.truth = dataclasses.replace(mech, mass_kg=mech.mass_kg * 1.2, com=mech.com + offset_m)
        self.g0 = gravity_in_b(mech, tare)
        self.offsets = self.stretch(self.g0)  # the tare, at rest: the spring zero

    def stretch(self, g: np.ndarray) -> np.ndarray:
        turned = dataclasses.replace(self.truth, gravity=np.asarray(g, float)[: self.mech.dim])
        return BenchPhysics(turned).unloaded.spring_stretch

    def point(self, turn: Rotation, rng: np.random.Generator | None, samples: int = SAMPLES) -> MassPoint:
        g = gravity_in_b(self.mech, turn)
        e = np.tile(self.stretch(g) - self.offsets, (samples, 1))
        if rng is not None:
            e = e + rng.normal(0.0, NOISE_M, e.shape)
        return point_from(e, np.tile(g, (samples, 1)), self.g0)

    @property
    def com_mm(self) -> np.ndarray:
        com = np.zeros(3)
        com[: self.mech.dim] = self.truth.com
        return com * 1e3


@pytest.fixture(scope="module")
def spatial() -> Mechanism:
    return load_mechanism("mm2_bench_ii")


@pytest.fixture(scope="module")
def planar() -> Mechanism:
    return load_mechanism("mm2_bench_i")


@pytest.fixture(scope="module")
def spatial_live(spatial) -> Estimator:
    return Estimator(spatial, "exact", sensor_noise_m=NOISE_M)


@pytest.fixture(scope="module")
def planar_live(planar) -> Estimator:
    return Estimator(planar, "exact", sensor_noise_m=NOISE_M)


SPATIAL_OFFSET = np.array([0.6, -0.48, 0.64]) * 1e-3  # 1 mm, along no axis
PLANAR_OFFSET = np.array([0.6, -0.8]) * 1e-3


@pytest.fixture(scope="module")
def spatial_bench(spatial) -> Bench:
    return Bench(spatial, SPATIAL_OFFSET, SPATIAL_TURNS["upright"])


@pytest.fixture(scope="module")
def spatial_points(spatial_bench) -> list[MassPoint]:
    rng = np.random.default_rng(20240611)
    return [spatial_bench.point(turn, rng) for turn in SPATIAL_TURNS.values()]


@pytest.fixture(scope="module")
def spatial_fit(spatial_points, spatial, spatial_live) -> MassFit:
    return fit_mass(spatial_points, spatial, estimator_for(spatial_live))


def errors(fit: MassFit, bench: Bench) -> tuple[float, np.ndarray]:
    """(mass error relative to the truth, com error in mm)."""
    return fit.mass_kg / bench.truth.mass_kg - 1.0, np.asarray(fit.com_mm) - bench.com_mm


def assert_truth_within(fit: MassFit, bench: Bench, sigmas: float = 3.0) -> None:
    assert abs(fit.mass_kg - bench.truth.mass_kg) <= sigmas * fit.sigma_mass_kg
    dim = bench.mech.dim
    off = np.abs(np.asarray(fit.com_mm) - bench.com_mm)[:dim]
    assert np.all(off <= sigmas * np.asarray(fit.sigma_com_mm)[:dim]), (off, fit.sigma_com_mm)


def test_the_fit_finds_the_true_mass_and_centre_of_mass_under_noise(spatial_fit, spatial_bench, spatial):
    fit, bench = spatial_fit, spatial_bench
    mass_error, com_error = errors(fit, bench)
    print(f"spatial: mass {mass_error:+.2e}, sigma {fit.sigma_mass_kg:.2e} kg; com {com_error} mm, {fit.sigma_com_mm}")
    assert abs(mass_error) < 0.01
    assert np.linalg.norm(com_error) < 0.1
    assert_truth_within(fit, bench)
    # The fit moved far from the file (20 % and 1 mm), and says what the file said.
    assert fit.file_mass_kg == spatial.mass_kg and fit.file_com_mm == [0.0, 0.0, 0.0]
    assert abs(fit.mass_kg - fit.file_mass_kg) > 1000 * fit.sigma_mass_kg
    assert fit.poses == 5 and len(fit.residual_force_n) == 5 and len(fit.residual_torque_nm) == 5
    assert 0.2 < fit.chi2 < 3.0
    assert any("chi-square" in n for n in fit.notes)
    np.testing.assert_allclose(fit.com_m, np.asarray(fit.com_mm) * 1e-3)


def test_the_live_estimator_is_not_touched(spatial_points, spatial, spatial_live):
    before = spatial_live.ref
    fit_mass(spatial_points, spatial, estimator_for(spatial_live))
    assert spatial_live.ref is before
    assert spatial_live.ref.mass_kg == spatial.mass_kg


def test_noise_free_points_give_the_truth_to_1e_6(spatial_bench, spatial, spatial_live):
    points = [spatial_bench.point(turn, None, samples=10) for turn in SPATIAL_TURNS.values()]
    fit = fit_mass(points, spatial, estimator_for(spatial_live))
    mass_error, com_error = errors(fit, spatial_bench)
    print(f"noise-free: mass {mass_error:+.2e} rel, com {com_error} mm")
    assert abs(mass_error) < 1e-6
    assert np.linalg.norm(com_error) < 1e-6 * np.linalg.norm(spatial_bench.com_mm)
    assert fit.rms_force_n < 1e-9 and fit.rms_torque_nm < 1e-11


def test_after_the_fit_an_unloaded_instrument_reads_zero_in_every_pose(
    spatial_fit, spatial_points, spatial_bench, spatial_live, spatial
):
    """The fit applied to the live estimator: its points, and fresh windows at every pose, read zero
    within 3 sigma; with the file's body they read the weight's error, far outside it."""
    est = Estimator(spatial, "exact", sensor_noise_m=NOISE_M)
    g0 = spatial_bench.g0

    def readings(points: list[MassPoint]) -> list[tuple[np.ndarray, np.ndarray]]:
        out = []
        for p in points:
            est.set_gravity(np.asarray(p.gravity))
            e = est.update(np.asarray(p.elongation_m))
            assert e.valid, e.reason
            assert e.sigma_force is not None and e.sigma_torque is not None
            se = np.concatenate([e.sigma_force, e.sigma_torque]) / np.sqrt(p.samples)
            out.append((np.concatenate([e.force, e.torque]), se))
        return out

    est.use(est.reference(g0))  # the file's body
    worst = max(float(np.max(np.abs(w) / se)) for w, se in readings(spatial_points))
    assert worst > 100  # the weight's error: what the fit is for
    est.use(est.reference(g0, spatial_fit.mass_kg, spatial_fit.com_m))
    for (w, se), force, torque in zip(
        readings(spatial_points), spatial_fit.residual_force_n, spatial_fit.residual_torque_nm, strict=True
    ):
        assert np.all(np.abs(w) <= 3 * se)
        np.testing.assert_allclose(w, [*force, *torque], atol=1e-3 * se.min())  # the fit's residuals, warm start aside
    # New windows: their own noise and the fit's error, both of about one window's standard error.
    rng = np.random.default_rng(7)
    fresh = [spatial_bench.point(turn, rng) for turn in SPATIAL_TURNS.values()]
    for w, se in readings(fresh):
        assert np.all(np.abs(w) <= 3 * np.sqrt(2) * se)


def test_a_planar_mechanism_fits_its_in_plane_centre_of_mass(planar, planar_live):
    bench = Bench(planar, PLANAR_OFFSET, PLANAR_TURNS["+0 z"])
    rng = np.random.default_rng(11)
    fit = fit_mass([bench.point(t, rng) for t in PLANAR_TURNS.values()], planar, estimator_for(planar_live))
    mass_error, com_error = errors(fit, bench)
    print(f"planar: mass {mass_error:+.2e}, sigma {fit.sigma_mass_kg:.2e} kg; com {com_error} mm, {fit.sigma_com_mm}")
    assert abs(mass_error) < 0.01
    assert np.linalg.norm(com_error) < 0.1
    assert_truth_within(fit, bench)
    assert fit.com_mm[2] == 0.0 and fit.sigma_com_mm[2] == 0.0
    assert all(r[2] == 0.0 for r in fit.residual_force_n)
    noise_free = fit_mass([bench.point(t, None, 10) for t in PLANAR_TURNS.values()], planar, estimator_for(planar_live))
    mass_error, com_error = errors(noise_free, bench)
    assert abs(mass_error) < 1e-6
    assert np.linalg.norm(com_error) < 1e-6 * np.linalg.norm(bench.com_mm)


def test_a_tare_at_another_pose_fits_the_same_body(spatial, spatial_live):
    """The tare taken on the base's side: gravity's changes are from there."""
    bench = Bench(spatial, SPATIAL_OFFSET, SPATIAL_TURNS["+90 y"])
    fit = fit_mass([bench.point(t, None, 10) for t in SPATIAL_TURNS.values()], spatial, estimator_for(spatial_live))
    mass_error, com_error = errors(fit, bench)
    assert abs(mass_error) < 1e-6
    assert np.linalg.norm(com_error) < 1e-6 * np.linalg.norm(bench.com_mm)


def test_turns_about_one_axis_leave_the_com_along_it_weakly_determined(spatial_bench, spatial, spatial_live):
    """Turned +-30 deg about x only, gravity moves mostly along y: the com along y is known only from
    gravity's small change along z. The fit stands, its notes say so and name the missing turn."""
    turns = [Rotation.identity(), *(Rotation.from_euler("x", a, degrees=True) for a in (30, -30))]
    rng = np.random.default_rng(3)
    fit = fit_mass([spatial_bench.point(t, rng) for t in turns], spatial, estimator_for(spatial_live))
    assert_truth_within(fit, spatial_bench)
    weak = [n for n in fit.notes if "weakly determined" in n]
    assert len(weak) == 1, fit.notes
    assert weak[0].startswith("the centre of mass along y is weakly determined")
    assert "turn the base about y as well" in weak[0]
    assert fit.sigma_com_mm[1] > 3 * max(fit.sigma_com_mm[0], fit.sigma_com_mm[2])


# Refusals


def test_fewer_than_three_points_are_refused(spatial_points, spatial, spatial_live):
    with pytest.raises(MassCalibrationError, match="2 points: the fit needs at least 3 poses"):
        fit_mass(spatial_points[1:3], spatial, estimator_for(spatial_live))


def test_points_under_different_tares_are_refused(spatial_points, spatial, spatial_live):
    other = dataclasses.replace(spatial_points[2], tare_gravity=[0.0, -G, 0.0])
    with pytest.raises(
        MassCalibrationError, match=r"point 2 was taken under another tare.*take every point under one tare"
    ):
        fit_mass([*spatial_points[:2], other, *spatial_points[3:]], spatial, estimator_for(spatial_live))


def test_poses_turned_about_one_axis_by_a_little_are_refused_naming_the_other(spatial_bench, spatial, spatial_live):
    turns = [Rotation.identity(), *(Rotation.from_euler("x", a, degrees=True) for a in (3, -3))]
    points = [spatial_bench.point(t, None, 10) for t in turns]
    with pytest.raises(
        MassCalibrationError, match=r"moves from the tare's along y only.*turn the base about y as well"
    ):
        fit_mass(points, spatial, estimator_for(spatial_live))


def test_poses_that_never_turn_are_refused(spatial_bench, spatial, spatial_live):
    points = [spatial_bench.point(Rotation.identity(), np.random.default_rng(i), 10) for i in range(3)]
    with pytest.raises(MassCalibrationError, match=r"within 0\.0 deg of the tare's; turn the base about x and y"):
        fit_mass(points, spatial, estimator_for(spatial_live))


def test_planar_poses_spread_too_little_are_refused(planar, planar_live):
    bench = Bench(planar, PLANAR_OFFSET, PLANAR_TURNS["+0 z"])
    points = [bench.point(Rotation.from_euler("z", a, degrees=True), None, 10) for a in (0, 6, -6)]
    with pytest.raises(
        MassCalibrationError, match=r"at \+0\.0, -6\.0, \+6\.0 deg from the tare's; turn the base about z"
    ):
        fit_mass(points, planar, estimator_for(planar_live))
    wide = [bench.point(Rotation.from_euler("z", a, degrees=True), None, 10) for a in (0, 10, 20)]
    fit = fit_mass(wide, planar, estimator_for(planar_live))  # 20 deg: accepted, and said to be weak
    assert any("weakly determined" in n and "spread the in-plane gravity further" in n for n in fit.notes)


def test_a_fit_that_does_not_converge_is_refused(spatial_points, spatial, spatial_live):
    with pytest.raises(MassCalibrationError, match="the fit did not converge in 1 evaluations"):
        fit_mass(spatial_points, spatial, estimator_for(spatial_live), max_evaluations=1)


def test_an_mm3_is_refused_its_joint_carries_the_weight():
    mech = load_mechanism("mm3_planar")
    with pytest.raises(MassCalibrationError, match="mm3_planar is an MM3: its joint carries A's weight"):
        fit_mass([], mech, lambda: Estimator(mech))


def test_a_papers_model_estimator_is_refused(spatial_points, spatial):
    with pytest.raises(MassCalibrationError, match=r"the fit's estimator is 'paper'.*make an 'exact' one"):
        fit_mass(spatial_points, spatial, lambda: Estimator(spatial, "paper"))


def test_a_point_whose_base_turned_during_the_window_is_refused():
    e = np.zeros((100, 4))
    g = np.tile([0.0, 0.0, -G], (100, 1))
    g[50:] = Rotation.from_euler("x", 2, degrees=True).inv().apply([0.0, 0.0, -G])
    with pytest.raises(MassCalibrationError, match=r"the base turned during the point: its gravity moved 1\.00 deg"):
        point_from(e, g, [0.0, 0.0, -G])
    g[50:] = Rotation.from_euler("x", 0.4, degrees=True).inv().apply([0.0, 0.0, -G])  # 0.2 deg from the mean
    p = point_from(e + 1e-6, g, [0.0, 0.0, -G])
    assert p.samples == 100 and p.elongation_m == pytest.approx([1e-6] * 4) and p.spread_m == pytest.approx([0.0] * 4)
    with pytest.raises(MassCalibrationError, match="gravities have shape"):
        point_from(e, g[:10], [0.0, 0.0, -G])
