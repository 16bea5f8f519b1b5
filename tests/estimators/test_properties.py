"""Property tests: random force-closed geometries, random loads, with and without noise."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

from estimators import Estimator
from estimators.mechanism import parse_mechanism
from estimators.stability import analyze
from simulated_hw import BenchPhysics


def spatial_doc(radius_b, radius_a, height_b, height_a, skew_deg, twist_deg, preload, k_cable, jitter):
    """Eight cables in two rings (a bench II family), each point moved by up to ``jitter`` mm."""
    rng = np.random.default_rng(int(jitter * 1e6))
    cables = []
    for ring, (zb, za, phase, sign0) in enumerate(
        [(height_b, height_a, 0.0, 1), (-height_b, -height_a, twist_deg, -1)]
    ):
        for i in range(4):
            phi = np.radians(phase + 90 * i)
            s = sign0 * (1 if i % 2 == 0 else -1)
            a = phi + s * np.radians(skew_deg)
            fixed = np.array([radius_b * np.cos(phi), radius_b * np.sin(phi), zb]) + rng.uniform(-jitter, jitter, 3)
            mobile = np.array([radius_a * np.cos(a), radius_a * np.sin(a), za]) + rng.uniform(-jitter, jitter, 3)
            cables.append(
                {
                    "name": f"c{ring}{i}",
                    "fixed_mm": fixed.tolist(),
                    "mobile_mm": mobile.tolist(),
                    "k_spring_n_per_mm": 0.6786,
                    "k_cable_n_per_mm": k_cable,
                    "preload_n": preload,
                }
            )
    return {
        "name": "random",
        "model": "MM2",
        "planar": False,
        "mass_kg": 0.02,
        "com_mm": [0.0, 0.0, 1.0],
        "point_p_mm": [0.0, 0.0, 15.0],
        "gravity": [0.0, 0.0, -9.81],
        "cable": cables,
    }


def planar_doc(half_span, out, up, preload, jitter):
    rng = np.random.default_rng(int(jitter * 1e6) + 1)
    cables = []
    for name, sx, sy in (("eu", -1, 1), ("el", -1, -1), ("fu", 1, 1), ("fl", 1, -1)):
        fixed = np.array([sx * (half_span + out), sy * up]) + rng.uniform(-jitter, jitter, 2)
        mobile = np.array([sx * half_span, 0.0]) + rng.uniform(-jitter, jitter, 2)
        cables.append(
            {
                "name": name,
                "fixed_mm": fixed.tolist(),
                "mobile_mm": mobile.tolist(),
                "k_spring_n_per_mm": 0.6786,
                "preload_n": preload,
            }
        )
    return {
        "name": "random_planar",
        "model": "MM2",
        "planar": True,
        "mass_kg": 0.01,
        "com_mm": [0.0, 0.0],
        "point_p_mm": [0.0, -8.0],
        "gravity": [0.0, -9.81],
        "cable": cables,
    }


unit3 = st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda v: np.linalg.norm(v) > 0.1)
spatial = st.builds(
    spatial_doc,
    st.floats(4, 8),
    st.floats(12, 20),
    st.floats(2, 6),
    st.floats(8, 16),
    st.floats(15, 35),
    st.floats(30, 60),
    st.floats(4, 8),
    st.floats(2, 10),
    st.floats(0, 1.5),
)
planar = st.builds(planar_doc, st.floats(5, 15), st.floats(5, 15), st.floats(6, 15), st.floats(4, 8), st.floats(0, 1.5))
SETTINGS = settings(
    max_examples=int(os.environ.get("PROPERTY_EXAMPLES", "25")),
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)


def well_conditioned(mech):
    """Force closure with margin: near-singular cable sets (cond(Q) in the thousands) are
    mechanisms where a micrometre of length moves the wrench by newtons; their estimates carry a
    sigma to match, and are not what this exactness test is about."""
    return analyze(mech).condition_q < 200


def round_trip(doc, load):
    mech = parse_mechanism(doc)
    assume(well_conditioned(mech))
    physics = BenchPhysics(mech)
    bal = physics.balance(load)
    assume(bal.tensions.min() > 0.2)  # a load that slackens a cable is a different test
    est = Estimator(mech)
    return est, physics, bal


@SETTINGS
@given(spatial, unit3, st.floats(0.1, 3.0))
def test_exact_recovers_random_spatial_loads(doc, direction, magnitude):
    load = magnitude * np.array(direction) / np.linalg.norm(direction)
    est, physics, bal = round_trip(doc, load)
    e = est.update(bal.spring_stretch - physics.unloaded.spring_stretch)
    assert e.valid, e.reason
    assert np.linalg.norm(e.force - load) <= 1e-6 * magnitude
    assert np.linalg.norm(e.torque) <= 1e-6 * magnitude * 0.05  # no couple applied (N m, 5 cm scale)


@SETTINGS
@given(planar, st.tuples(st.floats(-1, 1), st.floats(-1, 1)).filter(lambda v: np.hypot(*v) > 0.1), st.floats(0.1, 3.0))
def test_exact_recovers_random_planar_loads(doc, direction, magnitude):
    load = magnitude * np.array(direction) / np.hypot(*direction)
    est, physics, bal = round_trip(doc, load)
    e = est.update(bal.spring_stretch - physics.unloaded.spring_stretch)
    assert e.valid, e.reason
    assert np.linalg.norm(e.force[:2] - load) <= 1e-6 * magnitude


# A geometry (found by a local run) where the estimator's sigma is wrong, kept as a strict
# expected failure until the estimator is fixed: under 2 um of noise 11 % of the rows do not
# converge in 30 Gauss-Newton iterations, and the valid ones fall outside their reported sigma
# (within 1 sigma 61-64 %, within 2 sigma 88-91 %) although that sigma equals a finite-difference
# linearisation at the centre to 1e-6: the solve is not linear at the noise level and nothing
# says so. When it passes, hypothesis reports the example as an error: remove it then.
COUNTEREXAMPLE = json.loads((Path(__file__).parent / "sigma_counterexample.json").read_text())

INVALID_SHARE_MAX = 0.02  # chi2's false alarms are under 1 % (test_validity); measured 0-0.5 % here


@settings(max_examples=6, deadline=None)
@given(spatial, unit3, st.floats(0.5, 3.0), st.sampled_from(["exact", "paper"]))
@example(
    COUNTEREXAMPLE["doc"], tuple(COUNTEREXAMPLE["direction"]), COUNTEREXAMPLE["magnitude"], COUNTEREXAMPLE["model"]
).xfail(reason=COUNTEREXAMPLE["why"], raises=AssertionError)
def test_noise_stays_within_the_reported_sigma_at_the_expected_rate(doc, direction, magnitude, model):
    """2,000 noisy copies of one reading: at most 2 % of them invalid (a row the estimator cannot
    vouch for carries no sigma: NaN, never inside it), and each axis of the valid ones within 1
    sigma about 68 % of the time, 2 sigma 95 % (bounds of 4 and 2 binomial sigmas at n = 2,000:
    0.68 +- 0.05, 0.95 +- 0.02)."""
    load = magnitude * np.array(direction) / np.linalg.norm(direction)
    mech = parse_mechanism(doc)
    assume(well_conditioned(mech))
    physics = BenchPhysics(mech)
    bal = physics.balance(load)
    assume(bal.tensions.min() > 0.5)
    noise = 2e-6
    est = Estimator(mech, model, sensor_noise_m=noise, resolution_m=0.0)
    clean = bal.spring_stretch - physics.unloaded.spring_stretch
    rng = np.random.default_rng(7)
    noisy = clean + rng.normal(0.0, noise, (2000, mech.n_cables))
    b = est.estimate_batch(noisy)
    centre = est.estimate_batch(clean[None, :])
    assert centre.valid[0], centre.reason[0]
    invalid_share = 1.0 - b.valid.mean()
    assert invalid_share <= INVALID_SHARE_MAX, (invalid_share, sorted(set(b.reason))[:3])
    assert np.all(np.isfinite(b.sigma_force[b.valid]))
    z = (b.force[b.valid] - centre.force) / b.sigma_force[b.valid]
    within1 = np.mean(np.abs(z) < 1, axis=0)
    within2 = np.mean(np.abs(z) < 2, axis=0)
    assert np.all((within1 > 0.63) & (within1 < 0.73)), within1
    assert np.all((within2 > 0.93) & (within2 < 0.97)), within2
