"""The low-pass on the wrench: its cut-off at the device's own rate, and valid inputs only."""

from __future__ import annotations

import math

import numpy as np
import pytest

from daq_service.sinks.filters import SETTLE_TAU, LowPass

FC = 10.0


def run(lp: LowPass, t: np.ndarray, x: np.ndarray, valid=None, t_mono=None) -> tuple[np.ndarray, np.ndarray]:
    """The filter's output (first axis of the wrench) and its validity, sample by sample."""
    valid = np.ones(len(t), bool) if valid is None else valid
    t_mono = t if t_mono is None else t_mono
    ys, oks = [], []
    for ti, xi, vi, mi in zip(t, x, valid, t_mono, strict=True):
        y, ok = lp.update(np.array([xi, 0, 0, 0, 0, 0.0]), bool(vi), float(ti), float(mi))
        ys.append(y[0])
        oks.append(ok)
    return np.array(ys), np.array(oks)


def gain_db(t: np.ndarray, y: np.ndarray, f: float) -> float:
    """The amplitude of y at f (least squares on sin and cos over the last 2 s, whole periods), in dB."""
    keep = t >= t[-1] - 2.0
    basis = np.column_stack([np.sin(2 * np.pi * f * t[keep]), np.cos(2 * np.pi * f * t[keep])])
    (a, b), *_ = np.linalg.lstsq(basis, y[keep], rcond=None)
    return 20 * math.log10(math.hypot(a, b))


def sine_at(rate_hz: float, seconds: float = 4.0, f: float = FC, jitter: float = 0.0, seed: int = 0):
    t = np.arange(int(seconds * rate_hz)) / rate_hz
    if jitter:
        t = t + np.random.default_rng(seed).uniform(-jitter, jitter, len(t)) / rate_hz
    return t, np.sin(2 * np.pi * f * t)


@pytest.mark.parametrize("rate_hz", [500.0, 1000.0, 5000.0])
def test_the_cutoff_is_3_db_at_any_device_rate(rate_hz):
    t, x = sine_at(rate_hz)
    y, _ = run(LowPass(FC), t, x)
    assert gain_db(t, y, FC) == pytest.approx(-3.01, abs=0.1)
    # and one decade above it, a first-order roll-off: -20 dB (-19.5 at 500 Hz, where 100 Hz is a
    # fifth of the rate and the discrete filter departs from the analog one)
    t, x = sine_at(rate_hz, f=10 * FC)
    y, _ = run(LowPass(FC), t, x)
    assert gain_db(t, y, 10 * FC) == pytest.approx(-20.04, abs=0.75)


def test_a_step_reaches_63_percent_after_one_time_constant_and_a_sine_at_fc_lags_45_degrees():
    """The first-order low-pass's own definition: y = 1 - exp(-t / tau) for a unit step, tau = 1 / (2 pi fc);
    at fc the gain is 1 / sqrt(2) and the phase -45 degrees."""
    rate = 1000.0
    tau = 1.0 / (2 * np.pi * FC)
    t = np.arange(1, 400) / rate
    x = np.ones(len(t))
    lp = LowPass(FC)
    run(lp, np.array([0.0]), np.array([0.0]))  # the filter starts at 0 (its first valid input)
    y, ok = run(lp, t, x)
    np.testing.assert_allclose(y, 1.0 - np.exp(-t / tau), rtol=0, atol=1e-12)  # the discrete filter is exact here
    k = round(tau * rate)
    assert y[k - 1] == pytest.approx(1.0 - math.exp(-1.0), abs=0.01)  # 63 % after tau (16 ms at 10 Hz)
    assert lp.delay_s == pytest.approx(tau)
    assert ok[-1]
    t, x = sine_at(rate)
    y, _ = run(LowPass(FC), t, x)
    keep = t >= t[-1] - 2.0
    basis = np.column_stack([np.sin(2 * np.pi * FC * t[keep]), np.cos(2 * np.pi * FC * t[keep])])
    (a, b), *_ = np.linalg.lstsq(basis, y[keep], rcond=None)
    assert math.hypot(a, b) == pytest.approx(1 / math.sqrt(2), rel=0.01)
    # The sampled filter's exact response, H = alpha / (1 - (1 - alpha) e^(-j w T)): its phase leads
    # the analog -45 degrees by about half a sample (1.8 degrees at 10 Hz on 1 kHz).
    alpha = 1.0 - math.exp(-2 * math.pi * FC / rate)
    h = alpha / (1.0 - (1.0 - alpha) * np.exp(-2j * np.pi * FC / rate))
    assert complex(a, b) == pytest.approx(
        complex(abs(h) * math.cos(np.angle(h)), abs(h) * math.sin(np.angle(h))), abs=1e-3
    )
    assert math.degrees(math.atan2(b, a)) == pytest.approx(-45.0 + 180.0 * FC / rate, abs=0.2)


def test_invalid_inputs_are_never_averaged_in():
    """A run of invalid samples carrying a large value between valid ones: the output after them is
    the filter of the valid input alone, restarted (not the average of the two)."""
    rate, lp = 1000.0, LowPass(FC)
    t = np.arange(600) / rate
    x = np.where(t < 0.3, 1.0, 2.0)
    valid = np.ones(len(t), bool)
    x[200:210], valid[200:210] = 1000.0, False
    y, ok = run(lp, t, x, valid)
    assert np.all(y[200:210] == 1000.0) and not ok[200:210].any()
    tau = 1.0 / (2 * np.pi * FC)
    np.testing.assert_allclose(y[210:300], 1.0, rtol=0, atol=1e-12)  # restarted on 1.0: nothing of the 1000
    step = 1.0 + (1.0 - np.exp(-(t[300:] - t[299]) / tau))
    np.testing.assert_allclose(y[300:], step, rtol=0, atol=1e-9)


def test_500_hz_and_1_khz_attenuate_the_same_sine_alike():
    gains = []
    for rate in (500.0, 1000.0):
        t, x = sine_at(rate)
        y, _ = run(LowPass(FC), t, x)
        gains.append(gain_db(t, y, FC))
    assert abs(gains[0] - gains[1]) < 0.05, gains  # a filter tuned for 1 kHz fed at 500 Hz gives -7 dB


def test_jittered_sampling_still_cuts_at_fc():
    t, x = sine_at(1000.0, jitter=0.4)  # each sample up to 0.4 ms off its slot
    y, _ = run(LowPass(FC), t, x)
    assert gain_db(t, y, FC) == pytest.approx(-3.01, abs=0.15)


def test_the_host_clock_steps_in_when_the_device_time_does_not_increase():
    t, x = sine_at(500.0)
    y, ok = run(LowPass(FC), np.zeros_like(t), x, t_mono=t)  # a device clock stuck at 0
    assert gain_db(t, y, FC) == pytest.approx(-3.01, abs=0.1) and ok[-1]


def test_an_invalid_sample_resets_the_filter_and_nothing_of_it_leaks_through():
    rate, lp = 1000.0, LowPass(FC)
    t = np.arange(400) / rate
    x = np.zeros(len(t))
    valid = np.ones(len(t), bool)
    x[100], valid[100] = 1e6, False  # a garbage wrench from an invalid estimate
    y, ok = run(lp, t, x, valid)
    assert not ok[100] and y[100] == 1e6  # it comes out as it came in: invalid
    assert np.all(np.abs(y[101:]) == 0.0)  # the filter restarted on valid input: no trace of 1e6
    # Valid again once 3 time constants of device time of valid input have gone by.
    settle = SETTLE_TAU / (2 * np.pi * FC)
    first_valid = 101 + math.ceil(settle * rate - 1e-9)
    assert ok[:100].sum() == 100 - math.ceil(settle * rate - 1e-9)
    assert not ok[101:first_valid].any() and ok[first_valid:].all()


def test_nan_resets_too_and_the_settling_is_in_device_time_not_samples():
    lp = LowPass(FC)
    settle = SETTLE_TAU / (2 * np.pi * FC)  # 47.7 ms at 10 Hz
    waits = {}
    for rate in (500.0, 1000.0):
        t = np.arange(200) / rate
        x = np.ones(len(t))
        x[0] = math.nan  # valid said the estimator, but not a number: not taken in
        _, ok = run(lp, t, x)
        assert not ok[0]
        waits[rate] = int(np.argmax(ok)) - 1  # samples after the restart at sample 1
    assert waits == {500.0: math.ceil(settle * 500), 1000.0: math.ceil(settle * 1000)}


def test_a_gap_longer_than_the_settling_time_restarts_the_filter():
    lp = LowPass(FC)
    t = np.concatenate([np.arange(100) / 1000, 1.0 + np.arange(100) / 1000])  # 0.9 s with no sample
    x = np.concatenate([np.zeros(100), np.ones(100)])
    y, ok = run(lp, t, x)
    assert ok[99] and not ok[100] and y[100] == 1.0  # restarted at the first sample after the gap


def test_a_cutoff_above_the_devices_nyquist_never_gives_a_valid_output():
    t, x = sine_at(100.0, seconds=2.0)  # fc = 60 Hz on a 100 Hz device
    _, ok = run(LowPass(60.0), t, x)
    assert not ok.any()


def test_bad_cutoffs_are_refused():
    for bad in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(ValueError, match="cut-off"):
            LowPass(bad)
