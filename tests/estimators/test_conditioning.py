"""Every reading tells the truth: an ill-conditioned last step is refused (ok False, NaN), and a
geometry that is singular where the estimator works is refused when loaded."""

from __future__ import annotations

import dataclasses
import tomllib

import numpy as np
import pytest

from estimators import kernels as K
from estimators.mechanism import MechanismError, load_mechanism, packaged_mechanisms, parse_mechanism, validate_tare
from estimators.mm1 import MM1ClosedForm
from estimators.mm3 import MM3_NOT_FINITE, mm3_from_moment, mm3_reason
from estimators.statics import Model, solve_unloaded_balance


def mm3_rows(tips_m, moment_nm, sigma_moment_nm=1e-4):
    """Kernel rows as MM3 sees them: the tip S p_P and a wrench whose moment about O is given (the
    kernel's force at P with zero torque about P, so M_O = (p x F)_z); the sigma of U's moment row."""
    rows = np.zeros((len(tips_m), K.ROW))
    for row, tip in zip(rows, tips_m, strict=True):
        row[K.POSITION] = [tip[0], tip[1], 0.0]
        with np.errstate(invalid="ignore", divide="ignore"):  # P at O: no force gives that moment
            row[K.FORCE] = np.array([-tip[1], tip[0], 0.0]) * moment_nm / (tip[0] ** 2 + tip[1] ** 2)
        row[K.SIGMA_U] = [0, 0, 0, 0, 0, sigma_moment_nm]
    return rows


def mm3_doc(**changes):
    doc = tomllib.loads(packaged_mechanisms()["mm3_planar"].read_text())
    doc.update(changes)
    return doc


def test_mm3_well_conditioned_rows_are_the_moment_over_the_arm():
    mech = load_mechanism("mm3_planar")
    assert mech.min_arm_m == pytest.approx(1e-2 * np.hypot(15e-3, 15e-3))  # 0.21 mm
    rows = mm3_rows([(0.0, -0.025), (0.005, -0.0245)], 0.0375)  # 1.5 N along x at 25 mm
    ok = mm3_from_moment(rows, mech.load_direction, mech.min_arm_m)
    assert ok.tolist() == [True, True]
    np.testing.assert_allclose(rows[0, K.FORCE], [1.5, 0.0, 0.0], rtol=1e-12)
    np.testing.assert_allclose(rows[1, K.FORCE], [0.0375 / 0.0245, 0.0, 0.0], rtol=1e-12)
    np.testing.assert_allclose(rows[0, K.SIGMA_FORCE], [1e-4 / 0.025, 0.0, 0.0], rtol=1e-12)


@pytest.mark.parametrize("direction", [None, np.array([1.0, 0.0])], ids=["free", "load_direction"])
def test_mm3_p_one_micrometre_from_o_is_refused_not_50_kn(direction):
    """P 1 um below O, the moment of 1.5 N at 25 mm: the old quotient was 37,500 N, marked valid."""
    mech = load_mechanism("mm3_planar")
    rows = mm3_rows([(0.0, -0.025), (0.0, -1e-6), (0.0, 0.0)], 0.0375)
    ok = mm3_from_moment(rows, direction, mech.min_arm_m)
    assert ok.tolist() == [True, False, False]
    assert np.all(np.isnan(rows[1:, K.FORCE])) and np.all(np.isnan(rows[1:, K.SIGMA_FORCE]))
    assert np.all(np.isfinite(rows[0, K.FORCE]))
    what = "P" if direction is None else "the load's line"
    assert mm3_reason(rows[1], direction, mech.min_arm_m) == (
        f"MM3: lever arm of {what} about O is 1.0e-06 m, below the 2.1e-04 m the moment balance needs"
    )


def test_mm3_load_along_op_is_refused_at_run_time():
    """The load's direction d = y along OP (P below O): at the tare no arm at all (NaN before), and
    turned 0.2 deg, 87 um of arm, under the 212 um minimum (24.8 N for 0.1 mm of stretch before)."""
    mech = load_mechanism("mm3_planar")
    up = np.array([0.0, 1.0])
    turned = 0.025 * np.array([np.sin(np.radians(0.2)), -np.cos(np.radians(0.2))])
    rows = mm3_rows([(0.0, -0.025), turned, 0.025 * np.array([np.sin(0.5), -np.cos(0.5)])], 0.0375)
    ok = mm3_from_moment(rows, up, mech.min_arm_m)
    assert ok.tolist() == [False, False, True]
    assert np.isnan(rows[:2, K.FORCE]).all() and np.isfinite(rows[2, K.FORCE]).all()
    assert "below the 2.1e-04 m" in mm3_reason(rows[1], up, mech.min_arm_m)


def test_mm3_non_finite_moment_is_refused():
    mech = load_mechanism("mm3_planar")
    rows = mm3_rows([(0.0, -0.025), (0.0, -0.025)], 0.0375)
    rows[1, K.FORCE] = np.nan  # what a kernel row that did not converge may carry
    ok = mm3_from_moment(rows, mech.load_direction, mech.min_arm_m)
    assert ok.tolist() == [True, False]
    assert mm3_reason(rows[1], mech.load_direction, mech.min_arm_m) == MM3_NOT_FINITE
    assert MM3_NOT_FINITE == "MM3: the moment balance about O gave no finite force"


def test_mm3_direction_parallel_to_op_is_refused_by_the_loader():
    with pytest.raises(MechanismError) as info:
        parse_mechanism(mm3_doc(load_direction=[0.0, -1.0]), source="m.toml")
    message = str(info.value)
    assert message.startswith("m.toml: key 'load_direction': [0.0, -1.0] is parallel to OP at the nominal pose")
    assert "give the bench's direction across OP" in message and "\n" not in message


def test_mm3_p_at_o_is_refused_by_the_loader():
    with pytest.raises(
        MechanismError,
        match=r"m.toml: key 'point_p_mm': P is 0.001 mm from the joint O .* put P "
        "farther from O",
    ):
        parse_mechanism(mm3_doc(point_p_mm=[0.0, -0.001]), source="m.toml")


def test_mm3_direction_parallel_to_op_at_the_tare_is_refused_by_validate_tare():
    """A link whose centre of mass is off its axis hangs turned 0.89 deg: a load direction along
    OP at that tare passes the loader (0.39 mm of arm at the nominal pose) but not validate_tare."""
    doc = mm3_doc(mass_kg=0.1, com_mm=[10.0, -12.0])
    _, S = solve_unloaded_balance(Model(parse_mechanism(doc)))
    along = S[:2, :2] @ np.array([0.0, -1.0])
    mech = parse_mechanism({**doc, "load_direction": along.tolist()}, source="m.toml")
    with pytest.raises(MechanismError, match=r"key 'load_direction': .* is parallel to OP at the unloaded balance"):
        validate_tare(mech)


def test_every_packaged_file_passes_at_its_tare():
    for name in packaged_mechanisms():
        validate_tare(load_mechanism(name))


def radial_doc(model="MM2", through_o=True):
    """Planar cables whose lines all pass through A's origin: Q cannot resist a turn about it."""
    cables = []
    for i, a in enumerate(np.radians([30.0, 150.0, 210.0, 330.0][: 4 if model == "MM2" else 2])):
        u = np.array([np.cos(a), np.sin(a)]) if model == "MM2" else np.array([np.cos(a), 0.0]) / abs(np.cos(a))
        cables.append(
            {
                "name": f"c{i}",
                "fixed_mm": (20 * u).tolist(),
                "mobile_mm": (8 * u).tolist(),
                "k_spring_n_per_mm": 0.6786,
                "preload_n": 3.0,
            }
        )
    doc = {
        "name": "radial",
        "model": model,
        "planar": True,
        "mass_kg": 0.01,
        "com_mm": [0.0, 0.0],
        "point_p_mm": [0.0, -10.0],
        "gravity": [0.0, -9.81],
        "cable": cables,
    }
    return doc


@pytest.mark.parametrize("model", ["MM2", "MM3"])
def test_a_rank_deficient_structure_matrix_is_refused(model):
    with pytest.raises(MechanismError) as info:
        parse_mechanism(radial_doc(model), source="r.toml")
    message = str(info.value)
    assert message.startswith("r.toml: key 'cable': the structure matrix Q has rank")
    assert "move anchors (mobile_mm) or exits (fixed_mm)" in message and "\n" not in message


def test_the_same_cables_turned_off_the_centre_load():
    doc = radial_doc("MM2")
    for c, s in zip(doc["cable"], (0.3, -0.3, 0.3, -0.3), strict=True):
        x, y = c["mobile_mm"]
        c["mobile_mm"] = [x * np.cos(s) - y * np.sin(s), x * np.sin(s) + y * np.cos(s)]
    assert parse_mechanism(doc).dof == 3


def mm1_rows(closed, mech):
    """Elongations (N, n): one small row, one that shortens the paper's cable c (the file's a) to
    half the pulley radius of tangent length, one with a NaN reading of the file's cable a."""
    elong = np.zeros((3, mech.n_cables))
    elong[0] = 1e-5
    i = closed.index[2]
    elong[1, i] = (closed.R / 2 - closed.l0[2]) * mech.k_eq[i] / mech.k_spring[i]
    elong[2, 0] = np.nan
    return elong


@pytest.mark.parametrize("k_cable", [np.inf, 4000.0])
def test_mm1_ill_conditioned_rows_are_refused(k_cable):
    base = load_mechanism("mm1_reduced")
    mech = dataclasses.replace(base, k_cable=np.full(base.n_cables, k_cable))
    model = Model(mech)
    tare = solve_unloaded_balance(model)
    closed = MM1ClosedForm(mech, model.cables(*tare)[1], tare)
    elong = mm1_rows(closed, mech)
    force, ok = closed.force(elong)
    assert ok.tolist() == [True, False, False]
    assert np.isfinite(force[0]).all() and np.isnan(force[1:]).all()
    np.testing.assert_allclose(closed.tangent_lengths(elong[1])[0, 2], closed.R / 2)
    assert closed.reason(elong[1]) == (
        "MM1 closed form: the tangent length of cable a (a21, eq. 7-10) is 1 mm, under "
        "the pulley radius 2 mm that eq. 11-16 need"
    )
    assert closed.reason(elong[2]).startswith("MM1 closed form: the tangent length of cable a (a21, eq. 7-10) is nan")
