"""A tare during a recording, kills at any moment, rotation, and bad input."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pyarrow.csv as pacsv
import pyarrow.parquet as pq
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from daq_service.cli import main
from daq_service.pipeline import wait_for_samples
from daq_service.recording.replay import replay_recording
from daq_service.service import Service
from daq_service.settings import load_settings
from tests.conftest import Processes, daq_command, wait_until
from tests.recording.helpers import NS, forces, linear_messages, raw_seqs, stopped_samples


def _context(path: Path, topic: str) -> list[dict]:
    msgs, _ = linear_messages(path)
    return [json.loads(m.data) for _, c, m in msgs if c.topic == f"{NS}/context/{topic}"]


def test_a_tare_is_recorded_at_its_seq_and_replays_exactly(tmp_path, monkeypatch) -> None:
    path = tmp_path / "tare.mcap"
    settings = load_settings(
        None,
        data_dir=tmp_path / "data",
        status_line=False,
        zenoh={"enabled": False},
        api={"enabled": False},
        driver={"schedule": "none"},
        record={"path": str(path)},
    )
    service = Service(settings)
    service.start()
    try:
        assert wait_for_samples(service.pipeline, 1000, timeout=60)
        service.bench.set_sim_load([1.0, 0.5, -2.0])  # a load: the model's zero and the tare read it differently
        assert wait_for_samples(service.pipeline, 2000, timeout=60)
        service.bench.set_sim_load([0.0, 0.0, 0.0])
        assert wait_for_samples(service.pipeline, 2500, timeout=60)
        tare = service.bench.take_tare(samples=300)
        service.bench.set_sim_load([1.0, 0.5, -2.0])
        done = service.pipeline.counters.samples
        assert wait_for_samples(service.pipeline, done + 1500, timeout=60)
    finally:
        service.stop(summary=False)
    tares = _context(path, "tare")
    assert [t["source"] for t in tares] == ["model", "measured"]
    assert tares[1]["offsets_m"] == tare.offsets_m and tares[1]["tare"]["samples"] == 300
    seqs = raw_seqs(path)
    assert seqs[0] < tares[1]["seq"] < seqs[-1] and tares[0]["seq"] == seqs[0]
    msgs, _ = linear_messages(path)
    events = [json.loads(m.data) for _, c, m in msgs if c.topic == f"{NS}/events"]
    assert any(e["type"] == "tare" and e["seq"] == tares[1]["seq"] for e in events)
    replay_recording(path, tmp_path / "out.mcap")
    live, again = forces(path), forces(tmp_path / "out.mcap")
    assert sorted(again) == seqs
    a, b = np.array([live[s] for s in seqs]), np.array([again[s] for s in seqs])
    np.testing.assert_allclose(b, a, rtol=0, atol=1e-9, equal_nan=True)
    # The measured zero is not the model's (by the noise of its average at least): a replay that took it
    # one sample early or late would be off at that sample by far more than 1e-9 N.
    assert np.abs(np.subtract(tares[1]["offsets_m"], tares[0]["offsets_m"])).max() > 1e-9
    at = seqs.index(tares[1]["seq"])
    assert np.linalg.norm(a[at + 200] - a[at - 1]) > 0.5  # the load hung after the tare is read
    # CSV and Parquet are written in parts as the replay goes: in parts of 1,000 the same rows and
    # values as the recorded forces, every sample once.
    import daq_service.recording.replay as replay_module

    monkeypatch.setattr(replay_module, "PART_ROWS", 1000)
    for out in (tmp_path / "parts.csv", tmp_path / "parts.parquet"):
        replay_recording(path, out)
        t = (pq.read_table(out) if out.suffix == ".parquet" else pacsv.read_csv(out)).to_pydict()
        assert t["seq"] == seqs, out
        np.testing.assert_allclose(np.column_stack([t["fx"], t["fy"], t["fz"]]), a, rtol=0, atol=1e-9, equal_nan=True)


@pytest.mark.parametrize("after_s", [0.7, 2.3, 4.1])
def test_a_kill_of_everything_leaves_a_file_readable_to_its_last_chunk(tmp_path, after_s) -> None:
    """SIGKILL of the service and its recorder's process at once (the process group): no summary,
    and the file reads, and replays, up to its last complete chunk."""
    path = tmp_path / "killed.mcap"
    procs = Processes()
    try:
        p = procs.start(
            "run", "--rate", "1000", "--no-api", "--no-zenoh", "--quiet", "--record", str(path), start_new_session=True
        )
        wait_until(lambda: path.exists() and path.stat().st_size > 0, timeout=60)
        time.sleep(after_s)
        assert p.poll() is None, p.stderr.read() if p.stderr else ""
        os.killpg(p.pid, signal.SIGKILL)
        p.wait(10)
    finally:
        procs.close()
    msgs, tail = linear_messages(path)
    seqs = [json.loads(m.data)["seq"] for _, c, m in msgs if c.topic == f"{NS}/raw"]
    assert tail, "a killed recording has no summary: the linear read ends in the cut"
    assert seqs, f"no raw sample before the cut ({tail})"
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    topics = {c.topic for _, c, _ in msgs}
    assert {f"{NS}/measured_cf", f"{NS}/context/tare"} <= topics
    result = replay_recording(path, tmp_path / "out.csv")  # the replay takes it as it is
    assert result.samples == len(seqs)


def test_a_file_cut_anywhere_replays_to_its_last_chunk_or_says_why(tmp_path, capsys) -> None:
    """A finished recording cut in its header, in a chunk, in its summary and one byte short: each
    replays what it holds, or is refused in one line (nothing to replay yet); never a traceback."""
    path = tmp_path / "whole.mcap"
    assert (
        main(["run", "--rate", "1000", "--duration", "3", "--no-api", "--no-zenoh", "--quiet", "--record", str(path)])
        == 0
    )
    capsys.readouterr()
    data = path.read_bytes()
    whole = len(raw_seqs(path))
    for cut in (14, 28, 98, 300, len(data) // 2, len(data) - 5000, len(data) - 100, len(data) - 1):
        part = tmp_path / f"cut{cut}.mcap"
        part.write_bytes(data[:cut])
        code = main(["replay", str(part), "--output", str(tmp_path / f"cut{cut}.csv")])
        err = capsys.readouterr().err.strip()
        assert "Traceback" not in err
        if code == 0:
            rows = pacsv.read_csv(tmp_path / f"cut{cut}.csv").num_rows
            assert 0 < rows <= whole, (cut, rows)
            if cut >= len(data) - 5000:  # in the summary: every sample is in the data before it
                assert rows == whole, (cut, rows, whole)
        else:
            assert code == 2 and err.count("\n") == 0 and "no raw samples" in err, (cut, err)


def test_a_killed_service_leaves_its_recording_finished(tmp_path) -> None:
    """SIGKILL of the service alone: its recorder's process sees its pipe close and finishes the
    file, summary and all, with every sample handed over before the kill."""
    path = tmp_path / "orphan.mcap"
    procs = Processes()
    try:
        p = procs.start("run", "--rate", "1000", "--no-api", "--no-zenoh", "--quiet", "--record", str(path))
        wait_until(lambda: path.exists() and path.stat().st_size > 0, timeout=60)
        time.sleep(2.0)
        p.send_signal(signal.SIGKILL)
        p.wait(10)
    finally:
        procs.close()

    def finished():
        try:
            with open(path, "rb") as f:
                return make_reader(f).get_summary() is not None
        except Exception:  # noqa: BLE001 - not finished yet: the summary is written last
            return False

    wait_until(finished, timeout=30)
    msgs, tail = linear_messages(path)
    assert tail == "", tail
    seqs = [json.loads(m.data)["seq"] for _, c, m in msgs if c.topic == f"{NS}/raw"]
    assert len(seqs) >= 1000 and seqs == list(range(seqs[0], seqs[0] + len(seqs)))


@pytest.mark.parametrize("rotate", [["--record-rotate-s", "2"], ["--record-rotate-mb", "0.3"]], ids=["2 s", "0.3 MB"])
def test_rotation_loses_nothing(tmp_path, rotate) -> None:
    path = tmp_path / "rot.mcap"
    out = subprocess.run(
        daq_command(
            "run", "--rate", "1000", "--duration", "7", "--no-api", "--no-zenoh", "--quiet",
            "--record", str(path), *rotate,
        ),
        check=False, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    files = sorted(tmp_path.glob("rot-*.mcap"))
    assert [f.name for f in files][:3] == ["rot-0001.mcap", "rot-0002.mcap", "rot-0003.mcap"]
    assert len(files) >= 3 and not path.exists()
    every: list[int] = []
    for f in files:
        with open(f, "rb") as fh:
            reader = make_reader(fh)
            assert reader.get_summary() is not None  # each finished, each alone
            names = {a.name for a in reader.iter_attachments()}
        assert {"mechanism.toml", "settings.json", "tare.json", "calibration.json"} <= names
        if rotate[0] == "--record-rotate-mb" and f != files[-1]:
            # the size is looked at twice a second: a file ends within half a second's data past the limit
            assert 0.3e6 <= f.stat().st_size < 0.3e6 + 0.5 * 400e3, f.stat().st_size
        seqs = raw_seqs(f)
        assert _context(f, "tare")[0]["seq"] == seqs[0] == _context(f, "calibration")[0]["seq"]
        replayed = f.with_suffix(".csv")
        assert replay_recording(f, replayed).samples == len(seqs)
        # Each file alone replays to its recorded forces: its first samples from a cold start (the live
        # estimator had a warm one), to 1e-6 N; from its 50th on, to 1e-9 N.
        t = pacsv.read_csv(replayed).to_pydict()
        live = forces(f)
        err = np.array(
            [np.abs(np.array([t["fx"][i], t["fy"][i], t["fz"][i]]) - live[q]).max() for i, q in enumerate(t["seq"])]
        )
        assert np.nanmax(err) < 1e-6 and np.nanmax(err[50:]) < 1e-9, (f.name, np.nanmax(err), np.nanmax(err[50:]))
        every += seqs
    assert every == list(range(every[0], every[0] + len(every)))
    assert len(every) == stopped_samples(out.stderr)


def _error(argv: list[str], capsys) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith("daq-service: error: ")
    return err


def test_replay_of_a_missing_file(tmp_path, capsys) -> None:
    err = _error(["replay", str(tmp_path / "none.mcap"), "--output", str(tmp_path / "o.csv")], capsys)
    assert "no such recording" in err and "--record" in err


def test_replay_of_a_file_that_is_not_mcap(tmp_path, capsys) -> None:
    (tmp_path / "text.mcap").write_text("seq,fx\n1,2\n")
    err = _error(["replay", str(tmp_path / "text.mcap"), "--output", str(tmp_path / "o.csv")], capsys)
    assert "not an MCAP file" in err


def test_replay_of_an_mcap_without_raw_samples(tmp_path, capsys) -> None:
    with open(tmp_path / "empty.mcap", "wb") as f:
        w = Writer(f)
        w.start(profile="", library="test")
        sid = w.register_schema("other", "jsonschema", b"{}")
        cid = w.register_channel("/other", "json", sid)
        w.add_message(cid, 1, b"{}", 1)
        w.finish()
    err = _error(["replay", str(tmp_path / "empty.mcap"), "--output", str(tmp_path / "o.csv")], capsys)
    assert "no raw samples" in err and "--record" in err


def test_record_into_a_missing_folder(tmp_path, capsys) -> None:
    target = tmp_path / "nowhere" / "run.mcap"
    err = _error(["run", "--no-api", "--no-zenoh", "--quiet", "--duration", "1", "--record", str(target)], capsys)
    assert "does not exist" in err and "mkdir -p" in err
    assert not target.parent.exists()


def test_record_never_overwrites_a_recording(tmp_path, capsys) -> None:
    """An existing file, or one a rotation would come to, is refused at the start and kept."""
    old = tmp_path / "run.mcap"
    old.write_bytes(b"an earlier recording")
    err = _error(["run", "--no-api", "--no-zenoh", "--quiet", "--duration", "1", "--record", str(old)], capsys)
    assert "exists and is kept" in err
    later = tmp_path / "rot-0002.mcap"
    later.write_bytes(b"an earlier rotation")
    argv = ["run", "--no-api", "--no-zenoh", "--quiet", "--duration", "1", "--record", str(tmp_path / "rot.mcap")]
    err = _error([*argv, "--record-rotate-s", "1"], capsys)
    assert "rot-0002.mcap exists" in err
    assert old.read_bytes() == b"an earlier recording" and later.read_bytes() == b"an earlier rotation"
    assert not (tmp_path / "rot-0001.mcap").exists()


def test_a_recorder_that_dies_is_said_and_its_losses_counted(tmp_path) -> None:
    """The recorder's process killed under a running service: acquisition goes on, and the stop
    line says the recording stopped early, with every reading it lost counted."""
    path = tmp_path / "dies.mcap"
    procs = Processes()
    try:
        p = procs.start(
            "run", "--rate", "1000", "--duration", "6", "--no-api", "--no-zenoh", "--quiet", "--record", str(path)
        )
        wait_until(lambda: path.exists() and path.stat().st_size > 0, timeout=60)
        time.sleep(1.0)
        child = subprocess.run(
            ["pgrep", "-P", str(p.pid), "-f", "recording.process"], check=False, capture_output=True, text=True
        )
        (pid,) = child.stdout.split()
        os.kill(int(pid), signal.SIGKILL)
        _, err = p.communicate(timeout=60)
    finally:
        procs.close()
    assert p.returncode == 0, err
    stopped = stopped_samples(err)
    line = next(x for x in err.splitlines() if x.startswith("recorded: "))
    assert "the recording stopped early" in line, line
    handed, dropped = (int(x) for x in re.findall(r"(\d+) samples handed over to it, (\d+) dropped", line)[0])
    assert stopped > 5000 and dropped > 2000, (stopped, line)  # about 4 s of 6 at 1 kHz lost, and counted
    assert handed + dropped == stopped, line  # every reading either handed over or counted lost
    seqs = raw_seqs(path)  # what it wrote before it died reads back
    assert 0 < len(seqs) <= handed and seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    assert "Traceback" not in err


def test_record_to_a_file_that_is_not_mcap(tmp_path, capsys) -> None:
    err = _error(["run", "--no-api", "--no-zenoh", "--quiet", "--record", str(tmp_path / "run.csv")], capsys)
    assert ".mcap" in err


def test_run_replay_streams_a_recording_as_a_device(tmp_path) -> None:
    """``run --replay FILE.mcap``: the recorded raw samples again, the same seqs and values, new host times."""
    first, second = tmp_path / "first.mcap", tmp_path / "second.mcap"
    common = ["--no-api", "--no-zenoh", "--quiet"]
    for args in (
        ["--rate", "1000", "--duration", "2", "--schedule", "bench_ii", "--record", str(first)],
        ["--replay", str(first), "--duration", "5", "--record", str(second)],
    ):
        out = subprocess.run(
            daq_command("run", *common, *args), check=False, capture_output=True, text=True, timeout=120
        )
        assert out.returncode == 0, out.stderr
    a, b = linear_messages(first)[0], linear_messages(second)[0]
    raw_a = [json.loads(m.data) for _, c, m in a if c.topic == f"{NS}/raw"]
    raw_b = [json.loads(m.data) for _, c, m in b if c.topic == f"{NS}/raw"]
    assert [r["seq"] for r in raw_b] == [r["seq"] for r in raw_a]
    assert [r["values_m"] for r in raw_b] == [r["values_m"] for r in raw_a]
    assert raw_b[0]["t_wall"] > raw_a[-1]["t_wall"]  # streamed anew, after the first run
    span_a = raw_a[-1]["t_device"] - raw_a[0]["t_device"]
    span_b = raw_b[-1]["t_wall"] - raw_b[0]["t_wall"]
    assert span_b >= 0.9 * span_a  # at its own pace, not as fast as it can be read
