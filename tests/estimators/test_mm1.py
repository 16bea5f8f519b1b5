"""MM1's closed form (eq. 6-22, as printed) beside the general model."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from estimators import Estimator, load_mechanism
from estimators.mm1 import MM1ClosedForm
from simulated_hw import BenchPhysics


@pytest.fixture(scope="module")
def mm1():
    mech = load_mechanism("mm1_reduced")
    return mech, BenchPhysics(mech), Estimator(mech, "exact")


def test_in_its_limit_the_closed_form_is_eq5_less_the_weight(mm1):
    """R -> 0 and a tiny load: eq. 20-21 reduce to eq. 5's force, minus m_A g on F_ey."""
    mech, physics, exact = mm1
    tiny = dataclasses.replace(mech, extra={**mech.extra, "pulley_radius_mm": 1e-9})
    cf = MM1ClosedForm(tiny, exact.l0)
    elong = physics.balance(np.array([0.002, -0.003])).spring_stretch - physics.unloaded.spring_stretch
    eq5 = -(exact.Q0 @ (mech.k_spring * elong))[:2]
    got = cf.force(elong)[0, :2]
    np.testing.assert_allclose(got + [0.0, mech.mass_kg * 9.80665], eq5, atol=2e-6)


def test_how_far_the_printed_closed_form_is_from_the_general_model(mm1):
    """At the paper's loads of 1-6 N. Why they differ: see estimators/mm1.py (angles moved by each
    cable's own length only, no preload term, m_A g subtracted twice). Measured here: the closed
    form misses by far more than the exact model, which stays exact."""
    mech, physics, exact = mm1
    paper = Estimator(mech, "paper")
    closed = MM1ClosedForm(mech, exact.l0)
    for magnitude in (1.0, 2.0, 4.0, 6.0):
        load = np.array([0.0, -magnitude])
        elong = physics.balance(load).spring_stretch - physics.unloaded.spring_stretch
        e = exact.update(elong)
        cf = closed.force(elong)[0, :2]
        assert np.linalg.norm(e.force[:2] - load) < 1e-9 * magnitude
        error = np.linalg.norm(cf - load) / magnitude
        assert 0.5 < error < 1.5, f"closed form off by {error:.0%} at {magnitude} N"
        np.testing.assert_allclose(paper.update(elong).force, mech.vf * closed.force(elong)[0])


def test_a_file_without_the_papers_cable_order_is_refused(tmp_path):
    from estimators.mechanism import MechanismError

    mech = load_mechanism("mm1_reduced")
    bad = dataclasses.replace(mech, extra={k: v for k, v in mech.extra.items() if k != "mm1"})
    with pytest.raises(MechanismError, match="key 'mm1.cables'"):
        Estimator(bad, "paper")
