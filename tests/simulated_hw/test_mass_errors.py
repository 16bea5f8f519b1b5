"""The simulated bench's mass and centre-of-mass errors (--sim-mass-scale, --sim-com-offset-mm):
an estimator that believes the mechanism file reads them as an external wrench at P, known in
closed form. Unloaded, under the model's own tare."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.sim import SimDriver
from estimators import Estimator, load_mechanism
from estimators.mechanism import VectorError

MECH = load_mechanism("mm2_bench_ii")  # A 20 g, its centre of mass at A's origin, P 15 mm above it


def mean_wrench(driver: SimDriver, n: int = 2000) -> tuple[np.ndarray, np.ndarray]:
    est = Estimator(MECH)
    offsets = est.T0 / MECH.k_spring  # the model's tare: the unloaded balance the file describes
    driver.open()
    f, m = [], []
    for _ in range(n):
        s = driver.bench.tick()
        values = s.counts * driver.bench.scale.scale + driver.bench.scale.offset
        e = est.update(values - offsets)
        if e.valid:
            f.append(e.force)
            m.append(e.torque)
    assert len(f) > 0.9 * n
    return np.mean(f, axis=0), np.mean(m, axis=0)


def test_a_heavier_part_reads_as_its_extra_weight_at_p():
    f, m = mean_wrench(SimDriver(MECH, schedule="none", mass_scale=1.2))
    extra = 0.2 * MECH.mass_kg * MECH.gravity  # 4 g more, pulling down at A's origin: (0, 0, -0.0392) N
    np.testing.assert_allclose(f, extra, atol=2e-4)  # 0.2 mN: the mean of 2,000 samples of 1 um noise
    # The weight's line goes through P (both on A's axis): no moment about P.
    np.testing.assert_allclose(m, 0.0, atol=1e-5)


def test_a_moved_centre_of_mass_reads_as_the_weights_moment():
    f, m = mean_wrench(SimDriver(MECH, schedule="none", com_offset_m=np.array([1e-3, 0.0, 0.0])))
    weight = MECH.mass_kg * MECH.gravity
    np.testing.assert_allclose(f, 0.0, atol=2e-4)  # the same weight: no force
    # The weight 1 mm off in x: its moment r x W = (1 mm, 0, 0) x (0, 0, -0.196 N) = (0, 0.196, 0) mN m.
    np.testing.assert_allclose(m, np.cross([1e-3, 0.0, 0.0], weight), atol=1e-5)
    assert m[1] > 1.5e-4


def test_an_offset_of_the_wrong_size_is_refused():
    with pytest.raises(VectorError, match="spatial, give 3 numbers"):
        SimDriver(MECH, schedule="none", com_offset_m=np.array([1e-3, 0.0]))


def test_a_turned_bench_reads_the_weights_change_when_gravity_is_not_compensated():
    """The bench turned -90 degrees about x (gravity along +y in B): an estimator that keeps the
    file's gravity (-z) reads m (g_B - g_file) at A's centre of mass as an external wrench at P.
    Issue 18's starting point: what compensating gravity in every pose must remove."""
    driver = SimDriver(MECH, schedule="none")
    g_file = MECH.gravity.copy()
    g_b = np.array([0.0, 9.80665, 0.0])
    driver.bench.set_gravity(g_b)
    np.testing.assert_array_equal(driver.bench.gravity, g_b)
    f, m = mean_wrench(driver)
    error = MECH.mass_kg * (g_b - g_file)  # (0, 0.196, 0.196) N
    np.testing.assert_allclose(f, error, atol=2e-4)
    # Applied at the centre of mass (A's origin), 15 mm below P: (com - P) x F
    np.testing.assert_allclose(m, np.cross(MECH.com - MECH.point_p, error), atol=1e-5)
    assert abs(m[0]) > 2e-3
    driver.bench.set_gravity(None)  # back to the file's: nothing read
    f, m = mean_wrench(driver)
    np.testing.assert_allclose(f, 0.0, atol=2e-4)
    np.testing.assert_allclose(driver.bench.gravity, g_file)


def test_a_bench_with_dynamics_is_not_turned():
    driver = SimDriver(MECH, schedule="none", damping_n_s_per_m=5.0)
    with pytest.raises(ValueError, match="cannot be turned yet"):
        driver.bench.set_gravity(np.array([0.0, 9.8, 0.0]))
