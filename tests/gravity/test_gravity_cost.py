"""The benchmark's gravity row runs the real path: the arm's poses turn the estimates."""

from __future__ import annotations

import math

from daq_service.tools.benchmark import gravity_cost


def test_the_gravity_benchmark_measures_an_arm_that_turns_the_estimates():
    g = gravity_cost(n=7000)  # 1 s at 7 kHz: 1,000 poses at 0.05 deg each
    assert abs(g["turned_deg"] - 50.0) < 0.2
    assert all(math.isfinite(v) and v > 0 for v in g.values())
