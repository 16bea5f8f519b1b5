"""Tare: the zero of the spring sensors, taken at the current state, in elongation space.

The sensors read each spring's stretch; the estimator takes elongations from a zero. Before any
tare that zero is the model's (the stretch of the unloaded balance under gravity). A tare
averages N samples and makes their mean the zero: the estimate there becomes the unloaded
balance, whatever the model's error in preload or free length. It is refused while the reading
moves (a spread above the threshold) or while the device marks samples unusable (saturated,
faulty, incomplete), or while the base turns (a sample's gravity more than ``MAX_TURN_DEG`` from
the mean). A tare records the gravity it was taken under: its balance there is the estimator's
reference, so that it holds at any other orientation. An estimate the model cannot make valid
does not refuse a tare: a model far from the bench (springs stiffer than the file says) makes the
cable lengths disagree until the tare re-bases them, which is what the tare is for.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from datetime import UTC, datetime

import numpy as np

from daq_service.reading import Reading

DEFAULT_SAMPLES = 500
MAX_SAMPLES = 10_000  # an average the request waits for: 10 s at 1 kHz, 2 s at 5 kHz
MAX_SPREAD_M = 5e-6  # 1 sigma of any channel over the window: 5 um is a reading that moves
MAX_TURN_DEG = 0.5  # the base turning more than this during a tare: refused (its zero would be of no pose)


class TareRefused(RuntimeError):
    pass


@dataclass
class Tare:
    offsets_m: list[float]
    cables: list[str]
    taken_at: str
    samples: int
    spread_m: list[float]
    source: str = "measured"  # or "model"
    # m/s^2, B frame: the gravity it was taken under (its balance is the estimator's reference);
    # None for the model's zero and for a tare from before gravity was recorded: the file's.
    gravity: list[float] | None = None

    def as_dict(self) -> dict:
        return asdict(self)


def model_tare(offsets: np.ndarray, cables: tuple[str, ...]) -> Tare:
    return Tare(offsets.tolist(), list(cables), "", 0, [0.0] * len(offsets), "model")


def tare_from(readings: list[Reading], cables: tuple[str, ...], max_spread_m: float = MAX_SPREAD_M) -> Tare:
    unusable = [r for r in readings if r.sample.status.unusable]
    if unusable:
        raise TareRefused(f"{len(unusable)} of {len(readings)} samples unusable ({unusable[0].sample.status!r})")
    values = np.array([r.sample.values for r in readings])
    spread = values.std(axis=0)
    if np.any(spread > max_spread_m):
        worst = int(np.argmax(spread))
        raise TareRefused(
            f"the reading moves: cable {cables[worst]} spreads {spread[worst] * 1e6:.1f} um "
            f"(1 sigma) over {len(readings)} samples, more than {max_spread_m * 1e6:.1f} um"
        )
    gravity = [r.gravity for r in readings if r.gravity is not None]
    mean_gravity = None
    if gravity:
        g = np.asarray(gravity, dtype=float)
        mean_gravity = g.mean(axis=0)
        cos = (g @ mean_gravity) / (np.linalg.norm(g, axis=1) * np.linalg.norm(mean_gravity))
        turned = float(np.degrees(np.arccos(np.clip(cos.min(), -1.0, 1.0))))  # the farthest sample from the mean
        if turned > MAX_TURN_DEG:
            raise TareRefused(
                f"the base turned during the tare: its gravity moved {turned:.2f} deg (more than {MAX_TURN_DEG} deg) "
                f"over {len(readings)} samples; hold the instrument still"
            )
    return Tare(
        values.mean(axis=0).tolist(),
        list(cables),
        datetime.now(UTC).isoformat(),
        len(readings),
        spread.tolist(),
        gravity=None if mean_gravity is None else mean_gravity.tolist(),
    )
