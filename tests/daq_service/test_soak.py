"""A short soak with the overload of issue 8: 20 dashboard streams and 200 REST requests a second."""

from __future__ import annotations

import pytest

from daq_service.soak import soak

pytestmark = pytest.mark.hil


def test_a_short_soak_under_overload_loses_nothing_and_keeps_its_rate():
    r = soak(duration_s=20, rate_hz=1000, sse_clients=20, rest_rps=200)
    assert r["lost_samples"] == 0 and r["gaps"] == 0 and r["dropped_by_sinks"] == {"zenoh": 0}
    assert r["samples_received"] >= 0.99 * r["samples_produced"]
    assert r["rate_mean_hz"] > 990 and r["rate_min_hz"] > 950  # the load does not lower acquisition
    assert min(r["sse_events_per_client"]) > 20 * 20  # every stream kept being served, ~30 a second
    assert r["rest_requests"]["ok"] > 150 * 20 and r["rest_requests"]["failed"] == 0
    assert r["rss_growth_pct"] < 5.0
