"""The terminal's status line reads the pipeline's snapshot: a stopped stream says STALE."""

from __future__ import annotations

from daq_service.pipeline import Pipeline, wait_for_samples
from daq_service.status import RED, format_line
from drivers.sim import SimDriver
from estimators import Estimator, load_mechanism


def test_the_status_line_says_stale_with_the_state_once_samples_stop():
    mech = load_mechanism("mm2_bench_ii")
    pipe = Pipeline(SimDriver(mech, 500.0, "none"), Estimator(mech))
    assert format_line(pipe).startswith("waiting for samples")
    pipe.start()
    try:
        assert wait_for_samples(pipe, 50, 20)
        live = format_line(pipe)
    finally:
        pipe.stop()  # the state is DISABLED: what the line shows is no longer live
    stopped = format_line(pipe)
    colored = format_line(pipe, color=True)
    assert "ENABLED" in live and "STALE" not in live and live.startswith("F=[")
    assert stopped.startswith("STALE") and "DISABLED" in stopped and "(stale: DISABLED" in stopped
    assert colored.startswith(RED + "STALE") and RED + "DISABLED" in colored
