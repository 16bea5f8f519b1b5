from __future__ import annotations

import re

import numpy as np
import pytest

from estimators.mechanism import MechanismError, load_mechanism, packaged_mechanisms

GOOD = """
name = "tri"
model = "MM2"
planar = true
mass_kg = 0.01
com_mm = [0.0, 0.0]
point_p_mm = [0.0, 10.0]
gravity = [0.0, -9.81]
{cables}
"""
CABLE = """
[[cable]]
name = "c{i}"
fixed_mm = [{fx}, {fy}]
mobile_mm = [{mx}, {my}]
k_spring_n_per_mm = 0.6786
preload_n = 3.0
"""


def planar_file(tmp_path, n=4, **replace):
    cables = "".join(
        CABLE.format(i=i, fx=20 * np.cos(a), fy=20 * np.sin(a), mx=8 * np.cos(a + s), my=8 * np.sin(a + s))
        for i, a in enumerate(np.linspace(0, 2 * np.pi, n, endpoint=False))
        for s in [0.4 if i % 2 else -0.4]
    )
    text = GOOD.format(cables=cables)
    for old, new in replace.items():
        text = text.replace(old, new)
    path = tmp_path / "m.toml"
    path.write_text(text)
    return path


def test_packaged_bench_ii_loads_in_si():
    m = load_mechanism("mm2_bench_ii")
    assert "mm2_bench_ii" in packaged_mechanisms()
    assert (m.model, m.planar, m.n_cables, m.dof) == ("MM2", False, 8, 6)
    assert m.k_spring[0] == pytest.approx(678.6)  # N/m from 0.6786 N/mm
    assert m.k_eq[0] == pytest.approx(678.6 * 4000 / (678.6 + 4000))
    assert m.point_p[2] == pytest.approx(0.015)


def test_inextensible_cable_means_spring_alone(tmp_path):
    m = load_mechanism(planar_file(tmp_path))
    assert np.all(np.isinf(m.k_cable)) and np.allclose(m.k_eq, m.k_spring)


@pytest.mark.parametrize(
    "old,new,expect",
    [
        ('model = "MM2"', 'model = "MM9"', "key 'model': must be one of"),
        ("point_p_mm = [0.0, 10.0]", "point_p_mm = [0.0, 10.0, 1.0]", "key 'point_p_mm': expected 2 numbers"),
        ("mass_kg = 0.01", "", "key 'mass_kg': missing"),
        ("k_spring_n_per_mm = 0.6786", "k_spring_n_per_mm = -1", "key 'cable[0].k_spring_n_per_mm': must be positive"),
        ("planar = true", 'planar = "yes"', "key 'planar': expected true or false"),
    ],
)
def test_broken_file_names_file_key_and_fault(tmp_path, old, new, expect):
    path = planar_file(tmp_path, **{old: new})
    with pytest.raises(MechanismError) as info:
        load_mechanism(path)
    assert str(path) in str(info.value) and expect in str(info.value)


def test_too_few_cables_is_refused(tmp_path):
    with pytest.raises(MechanismError, match="3 cables cannot hold 3 degrees of freedom"):
        load_mechanism(planar_file(tmp_path, n=3))


def test_not_toml_and_unknown_name(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("name = [")
    with pytest.raises(MechanismError, match="not valid TOML"):
        load_mechanism(bad)
    with pytest.raises(MechanismError, match="no such mechanism file, nor a packaged mechanism"):
        load_mechanism("no_such_bench")


def test_extra_keys_are_kept(tmp_path):
    m = load_mechanism(planar_file(tmp_path, **{'name = "tri"': 'name = "tri"\npulley_radius_mm = 3.46'}))
    assert m.extra == {"pulley_radius_mm": 3.46}


def test_mm1_pulley_larger_than_a_cable_is_refused(tmp_path):
    path = tmp_path / "mm1.toml"
    path.write_text(
        packaged_mechanisms()["mm1_reduced"].read_text().replace("pulley_radius_mm = 2.0", "pulley_radius_mm = 18.5")
    )
    expected = r"key 'pulley_radius_mm': 18\.5 mm is not less than the 18 mm of cable 'a'"
    with pytest.raises(MechanismError, match=expected):
        load_mechanism(path)


def test_size_and_mm3_minimum_arm():
    m = load_mechanism("mm2_bench_i")
    assert m.size_m == pytest.approx(0.030) and m.min_arm_m == pytest.approx(3e-4)


def _with_motors(edit):
    """bench II with motors, as text, after ``edit``: a file one key wrong."""
    import tomllib

    from estimators.mechanism import parse_mechanism

    doc = tomllib.loads(packaged_mechanisms()["mm2_bench_ii_motors"].read_text())
    edit(doc)
    return parse_mechanism(doc, source="motors.toml")


def test_motors_are_read_in_si_and_their_mistakes_named():
    m = load_mechanism("mm2_bench_ii_motors")
    assert len(m.motors) == 8 and m.motors[0].pulley_radius_m == 0.005 and m.tension_range_n == (1.0, 30.0)
    assert load_mechanism("mm2_bench_ii").motors is None
    with pytest.raises(MechanismError, match=re.escape("7 of 8 cables have a [cable.motor]")):
        _with_motors(lambda d: d["cable"][3].pop("motor"))
    with pytest.raises(MechanismError, match=re.escape("key 'actuation': missing")):
        _with_motors(lambda d: d.pop("actuation"))
    with pytest.raises(MechanismError, match=re.escape("key 'cable[2].motor.angle_max_rad': -70.0 rad is not above")):
        _with_motors(lambda d: d["cable"][2]["motor"].update(angle_max_rad=-70.0))
    with pytest.raises(MechanismError, match=re.escape("key 'cable[0].motor.pulley_radius_mm': must be positive")):
        _with_motors(lambda d: d["cable"][0]["motor"].update(pulley_radius_mm=0))
    with pytest.raises(MechanismError, match=re.escape("key 'actuation.tension_max_n': 0.5 N is not above")):
        _with_motors(lambda d: d["actuation"].update(tension_max_n=0.5))
