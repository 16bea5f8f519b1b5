"""MM1's closed form (eq. 6-22) beside the general model, on the same geometry."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from estimators import Estimator, load_mechanism
from estimators.mechanism import MechanismError
from estimators.mm1 import MM1ClosedForm
from simulated_hw import BenchPhysics

G = 9.80665
LOADS = [(m, d) for m in (0.01, 1.0, 6.0) for d in ((0.0, -1.0), (1.0, 0.0), (-0.6, 0.8))]


@pytest.fixture(scope="module", params=[np.inf, 4000.0], ids=["inextensible", "cable_4_N_per_mm"])
def mm1(request):
    base = load_mechanism("mm1_reduced")
    mech = dataclasses.replace(base, k_cable=np.full(base.n_cables, request.param))
    physics, exact = BenchPhysics(mech), Estimator(mech, "exact")
    return mech, physics, exact, MM1ClosedForm(mech, exact.l0)


def eq5_from_the_simulator(mech, physics, bal):
    """eq. 5's force, -sum dT_i r_i, with r_i and dT_i from the simulator's own tare and balance
    (its code, not the estimator's): the known answer of the closed form on the same geometry."""
    tare = physics.unloaded
    anchors = tare.position[:2] + mech.mobile @ tare.rotation[:2, :2].T
    r = (mech.fixed - anchors) / np.linalg.norm(mech.fixed - anchors, axis=1)[:, None]
    return -(r.T @ (bal.tensions - tare.tensions))


@pytest.mark.parametrize("magnitude,direction", LOADS)
def test_the_closed_form_is_eq5_at_the_tare_less_the_weight(mm1, magnitude, direction):
    """With sigma from the pulley's geometry, eq. 13-16's alpha cancels the change of atan(R/a1)
    (see estimators/mm1.py), so eq. 20-21 are eq. 5 at the tare less m_A g, at any load. The
    tensions are k_spring x the spring's stretch (the estimator's convention). Before: k_eq x the
    stretch, 14.5 % low with a 4 N/mm cable, and sigma from the cable line, 3-7 % off (atan(R/a)
    counted twice); together 16-20 % off eq. 5."""
    mech, physics, _, closed = mm1
    load = magnitude * np.array(direction)
    bal = physics.balance(load)
    force, ok = closed.force(bal.spring_stretch - physics.unloaded.spring_stretch)
    assert ok.tolist() == [True]
    eq5 = eq5_from_the_simulator(mech, physics, bal)
    # Measured: 1e-13 of the load at 0.01 N, 2e-16 at 6 N (two tares, solved apart, agree to 1e-13 m).
    np.testing.assert_allclose(force[0, :2] + [0.0, mech.mass_kg * G], eq5, rtol=0, atol=1e-9 * magnitude)
    assert force[0, 2] == 0.0


def test_the_closed_form_misses_the_load_as_eq5_does(mm1):
    """At the paper's loads the closed form misses by eq. 5's (Q_1 - Q_0) T_1 term, first order in
    the load (74-77 % of a downward load on mm1_reduced, at 0.01 N as at 6 N), and by m_A g; the
    exact model does not. A known answer, not a band: the miss is what eq. 5's and the weight's add to."""
    mech, physics, exact, closed = mm1
    for magnitude in (1.0, 2.0, 4.0, 6.0):
        load = np.array([0.0, -magnitude])
        bal = physics.balance(load)
        elong = bal.spring_stretch - physics.unloaded.spring_stretch
        assert np.linalg.norm(exact.update(elong).force[:2] - load) < 1e-9 * magnitude
        miss = closed.force(elong)[0][0, :2] - load
        expected = eq5_from_the_simulator(mech, physics, bal) - load - [0.0, mech.mass_kg * G]
        np.testing.assert_allclose(miss, expected, rtol=0, atol=1e-9 * magnitude)


def test_sigma_is_the_pulley_centre_line_and_eq17_18_hold_by_symmetry(mm1):
    """Each cable leaves its pulley tangentially: sigma (to the pulley's centre) differs from the
    cable line by atan(R/a0), 6.34 deg on mm1_reduced (R = 2 mm, a0 = 18 mm)."""
    _, _, _, closed = mm1
    assert np.degrees(np.arctan(closed.R / closed.l0)) == pytest.approx(np.full(4, 6.34), abs=0.01)
    sa, sb, sc, sd = closed.sigma
    assert sa == pytest.approx(sb, abs=1e-12) and sc == pytest.approx(sd, abs=1e-12)  # eq. 17, 18
    line = np.degrees(np.arctan2(7.8112, 16.2168))  # the file's cable lines at the nominal pose
    assert np.degrees(sa) == pytest.approx(line + 6.3402, abs=0.1)
    assert np.degrees(sc) == pytest.approx(line - 6.3402, abs=0.1)


def test_a_file_without_the_papers_cable_order_is_refused():
    mech = load_mechanism("mm1_reduced")
    bad = dataclasses.replace(mech, extra={k: v for k, v in mech.extra.items() if k != "mm1"})
    with pytest.raises(MechanismError, match=r"key 'mm1\.cables'"):
        Estimator(bad, "paper")


def test_a_pulley_larger_than_its_cable_is_refused():
    mech = load_mechanism("mm1_reduced")
    big = dataclasses.replace(mech, extra={**mech.extra, "pulley_radius_mm": 20.0})
    with pytest.raises(MechanismError, match=r"key 'pulley_radius_mm': 20 mm is more than the 18.* mm tangent length"):
        MM1ClosedForm(big, mech.l_nominal)


def test_the_paper_estimator_reads_mm1_through_its_closed_form_and_its_guard():
    from estimators import kernels as K

    mech = load_mechanism("mm1_reduced")
    paper = Estimator(mech, "paper")
    closed = MM1ClosedForm(mech, paper.l0, (paper.p0, paper.S0))
    e = np.array([2e-5, -1e-5, 1.5e-5, -5e-6])
    vf = mech.vf if mech.vf is not None else 1.0
    np.testing.assert_allclose(paper.update(e).force, vf * closed.force(e)[0][0], rtol=1e-12)
    # Cable a shortened until its tangent is under the pulley's radius: the kernel's rows are fine
    # (forward kinematics is not the closed form), the closed form's last step is refused.
    a = closed.index[0]
    short = e.copy()
    short[a] = (closed.R * 0.5 - closed.l0[0]) * closed.k_eq[0] / closed.k_spring[0]
    rows = np.zeros((2, K.ROW))
    out, ok = paper._finish(rows, np.vstack([e, short]))
    assert ok.tolist() == [True, False]
    why = paper._model_reason(out[1], short)
    assert why.startswith("MM1 closed form: the tangent length of cable") and mech.cable_names[a] in why
