"""Reading recordings back with the mcap library's own readers (and mcap_ros2's decoder)."""

from __future__ import annotations

import functools
import io
import json
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

NS = "/miri/bench"


class Unseekable(io.RawIOBase):
    """A file that says it cannot seek: ``make_reader`` then reads it linearly (NonSeekingReader),
    as a killed recording (no summary at its end) must be read."""

    def __init__(self, path: Path) -> None:
        self._f = open(path, "rb")  # noqa: SIM115 - closed with this object

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return False

    def readinto(self, b: Any) -> int:
        return self._f.readinto(b)

    def close(self) -> None:
        self._f.close()
        super().close()


def linear_messages(path: Path) -> tuple[list[tuple[Any, Any, Any]], str]:
    """Every message in file order, read linearly; and the error that ended it early ("" if none)."""
    out: list[tuple[Any, Any, Any]] = []
    with io.BufferedReader(Unseekable(path)) as f:
        try:
            for item in make_reader(f).iter_messages(log_time_order=False):
                out.append(item)
        except (McapError, EOFError) as exc:
            return out, f"{type(exc).__name__}: {exc}"
    return out, ""


def raw_seqs(path: Path) -> list[int]:
    msgs, _ = linear_messages(path)
    return [json.loads(m.data)["seq"] for _, c, m in msgs if c.topic == f"{NS}/raw"]


def decoded(path: Path, topic: str) -> dict[int, Any]:
    """A finished recording's messages on ``topic``, decoded, by their sample's seq: a sample's
    messages share its log time, which its raw message's JSON names the seq of. Decoded once per
    file (its size and time say which) and topic: the module's tests share one recording."""
    st = Path(path).stat()
    return _decoded(str(path), topic, st.st_size, st.st_mtime_ns)


@functools.lru_cache(maxsize=32)
def _decoded(path: str, topic: str, _size: int, _mtime: int) -> dict[int, Any]:
    msgs, _ = linear_messages(Path(path))
    seq_at = {m.log_time: json.loads(m.data)["seq"] for _, c, m in msgs if c.topic == f"{NS}/raw"}
    assert len(seq_at) == len([1 for _, c, _ in msgs if c.topic == f"{NS}/raw"]), "one log time per sample"
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        out = {}
        for _, _, m, d in reader.iter_decoded_messages(topics=[topic]):
            key = seq_at.get(m.log_time, -m.log_time)  # operating states: no sample of theirs
            assert key not in out, f"two messages on {topic} for seq {key}"
            out[key] = d
        return out


def forces(path: Path) -> dict[int, np.ndarray]:
    return {
        seq: np.array([w.wrench.force.x, w.wrench.force.y, w.wrench.force.z])
        for seq, w in decoded(path, f"{NS}/measured_cf").items()
    }


def stopped_samples(stderr: str) -> int:
    """The service's own count, from its last line "stopped: N samples, ..."."""
    line = next(x for x in stderr.splitlines() if x.startswith("stopped: "))
    return int(line.split()[1])
