"""The fault campaign: each fault on the simulator, every reading published valid checked against the
load the simulator had hung; and the same tests re-run offline on the recorded rows."""

from __future__ import annotations

import numpy as np
import pyarrow.csv as pacsv
import pytest

from daq_service.offline import estimate_file
from daq_service.tools.campaign import Fault, faults, run_campaign, run_fault
from estimators import Estimator, load_mechanism

pytestmark = pytest.mark.hil  # real threads and real seconds for the faults that stop the device

SAMPLES = 3000


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory):
    out = tmp_path_factory.mktemp("campaign")
    return {o.fault: o for o in run_campaign(samples=SAMPLES, out_dir=out)}, out


def test_no_detectable_fault_publishes_a_wrong_value_as_valid(outcomes):
    by_name, _ = outcomes
    assert len(by_name) == len(faults(SAMPLES)[0])
    for o in by_name.values():
        assert o.stale_served_valid == 0, o
        assert o.published > 0.5 * SAMPLES, o
        if o.detectable:
            assert o.wrong_valid == 0, o


def test_each_fault_is_seen_for_what_it_is(outcomes):
    by_name, _ = outcomes
    clean = by_name["clean bench (1 um noise)"]
    assert clean.published - clean.valid <= 0.01 * clean.published  # false alarms at most 1 %
    third = SAMPLES // 3
    for name in (
        "noise 5 um (5x declared)",
        "noise 20 um (20x declared)",
        "noise 200 um (a burst)",
        "one channel off by 50 um",
    ):
        assert by_name[name].published - by_name[name].valid >= 0.98 * third, by_name[name]
    for name in ("garbage on the line for 1.5 s", "device killed for 1.5 s", "exception in the loop (a 7-offset tare)"):
        assert by_name[name].fault_seen, by_name[name]
    assert by_name["device restart (sequence back to 0)"].valid > 0.98 * SAMPLES
    # The model error the redundancy cannot see: the campaign's check does find wrong valid values.
    assert by_name["springs 10 % stiffer than the file (model error, tared)"].wrong_valid > 0


def test_the_check_itself_can_fail():
    """With the consistency tests switched off, 20 um of noise publishes wrong values as valid."""
    mech = load_mechanism("mm2_bench_ii")

    def blind():
        est = Estimator(mech)
        est.consistency.enabled = False
        return est

    o = run_fault(mech, Fault("noise 20 um, tests off", noise_m=20e-6), SAMPLES, (1000, 2000), estimator_factory=blind)
    assert o.wrong_valid > 100


def test_estimate_re_runs_the_same_tests_on_the_recorded_rows(outcomes, tmp_path):
    by_name, out = outcomes
    names = [f.name for f in faults(SAMPLES)[0]]
    k = names.index("noise 20 um (20x declared)")
    src, dst = out / f"fault_{k:02d}.csv", tmp_path / "est.csv"
    estimate_file("mm2_bench_ii", src, dst)
    t = pacsv.read_csv(dst).to_pydict()
    truth = pacsv.read_csv(src).to_pydict()
    valid = np.array(t["valid"])
    assert len(valid) == by_name[names[k]].published
    assert abs(int(valid.sum()) - by_name[names[k]].valid) <= 5  # the live run reset its windows at the tare
    f = np.column_stack([t["fx"], t["fy"], t["fz"]])
    sigma = np.column_stack([t["sigma_fx"], t["sigma_fy"], t["sigma_fz"]])
    true = np.column_stack([truth["true_fx"], truth["true_fy"], truth["true_fz"]])
    assert not np.any((np.abs(f - true) > 5 * sigma)[valid].any(axis=1))
    assert all(r for r, v in zip(t["reason"], valid, strict=True) if not v)


def test_estimate_re_runs_a_declared_stiffness_uncertainty_too(outcomes, tmp_path):
    by_name, out = outcomes
    names = [f.name for f in faults(SAMPLES)[0]]
    k = next(i for i, n in enumerate(names) if "declared (stiffness_uncertainty" in n)
    u = by_name[names[k]].declared_stiffness_uncertainty
    assert u == 0.1
    src, dst = out / f"fault_{k:02d}.csv", tmp_path / "est.csv"
    estimate_file("mm2_bench_ii", src, dst, stiffness_uncertainty=u)
    t, truth = pacsv.read_csv(dst).to_pydict(), pacsv.read_csv(src).to_pydict()
    valid = np.array(t["valid"])
    assert valid.mean() > 0.98
    f = np.column_stack([t["fx"], t["fy"], t["fz"]])
    sigma = np.column_stack([t["sigma_fx"], t["sigma_fy"], t["sigma_fz"]])
    true = np.column_stack([truth["true_fx"], truth["true_fy"], truth["true_fz"]])
    assert not np.any((np.abs(f - true) > 5 * sigma)[valid].any(axis=1))
