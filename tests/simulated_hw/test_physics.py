"""The simulated bench's statics after loads far outside the working range."""

from __future__ import annotations

import numpy as np
import pytest

from estimators import load_mechanism
from simulated_hw.physics import BenchPhysics, NoBalance


@pytest.mark.parametrize("name", ["mm2_bench_ii", "mm2_bench_i", "mm1_reduced", "mm3_planar"])
def test_extreme_and_impossible_loads_leave_the_bench_as_a_fresh_one(name):
    mech = load_mechanism(name)
    worn = BenchPhysics(mech)
    with pytest.raises(NoBalance, match=f"{name}: no balance under force"):
        worn.balance(np.array([1e300, 0.0, 0.0]))
    for extreme in ([100.0, 100.0, 0.0], [-100.0, 0.0, 0.0], [0.0, -99.0, 0.0]):
        worn.balance(np.array(extreme))
    for given in ([0.0, -5.0, 0.0], [3.0, 2.0, 0.0], [0.0, 0.0, 0.0]):  # the paper's range: one balance
        load = np.array(given)
        assert worn.balance(load).tip == pytest.approx(BenchPhysics(mech).balance(load).tip, abs=1e-9)
