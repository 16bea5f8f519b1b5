"""The README's first session, run as it is written: the block between its walkthrough markers goes
to bash against `daq-service run` started as the README starts it (its port, data folder and zenoh
endpoint set through the environment, so the command line is the README's)."""

from __future__ import annotations

import json
import os
import re
import subprocess

import httpx
import pytest

from ..conftest import ROOT, free_port, wait_until

pytestmark = pytest.mark.hil


def walkthrough() -> str:
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    block = re.search(r"<!-- walkthrough:[^\n]*-->\n```bash\n(.*?)```\n<!-- walkthrough: end -->", readme, re.DOTALL)
    assert block, "the README's walkthrough block is gone"
    return block.group(1)


def test_the_readme_first_session_runs_as_written(procs, tmp_path):
    script = walkthrough()
    assert script.startswith("export DAQ_TOKEN=the-token-it-printed\n")
    port = free_port()
    env = {
        "DAQ_API__PORT": str(port),
        "DAQ_DATA_DIR": str(tmp_path),
        "DAQ_STATUS_LINE": "false",
        "DAQ_ZENOH__LISTEN": json.dumps([f"tcp/127.0.0.1:{free_port()}"]),
    }
    env.pop("DAQ_TOKEN", None)
    service = procs.start("run", env=env)  # the README's `daq-service run`, nothing added
    base = f"http://127.0.0.1:{port}"

    def up():
        assert service.poll() is None, service.stderr.read()
        try:
            return httpx.get(base + "/api/v1/readings/latest", timeout=2).status_code == 200
        except httpx.TransportError:
            return False

    wait_until(up, timeout=60)
    lines = []
    while not (token := re.search(r"Bearer \.\.\.\): (\S+)", "".join(lines))):
        lines.append(service.stderr.readline())
    assert "simulator: nothing hung at P" in "".join(lines)
    run = subprocess.run(
        ["bash", "-c", script.replace("the-token-it-printed", token.group(1))],
        capture_output=True,
        text=True,
        timeout=400,
        cwd=tmp_path,
        check=False,
        env={**os.environ, "DAQ_URL": base, "PATH": os.environ["PATH"]},
    )
    out, err = run.stdout, run.stderr
    # Every step but the one the README says is refused went through.
    errors = [line for line in err.splitlines() if line.startswith("daq-service: error")]
    assert len(errors) == 1 and "409" in errors[0] and "[0.0, 0.0, -2.0] N hung at P" in errors[0], err
    assert run.returncode == 0, err
    # The fit is a matrix, with leave-one-out residuals above zero (six points, not interpolated).
    fit = json.loads(re.search(r'\{\n "kind": "matrix".*?\n\}', out, re.DOTALL).group(0))
    assert all(v > 0 for v in fit["residual_rms_n"][:3])
    # The run completed, tared by itself, on the calibrated bench, with its seven steps.
    listed = [line for line in out.splitlines() if "bench_ii" in line and "completed" in line and "steps" in line]
    assert len(listed) == 1 and "7/7 steps" in listed[0], out
    assert httpx.get(base + "/api/v1/sim/load", timeout=5).json()["hung"] == [0.0, 0.0, 0.0]  # given back
    assert httpx.get(base + "/api/v1/calibration", timeout=5).json()["active"]["fit"]["kind"] == "matrix"
    errors_pct = [float(m) for m in re.findall(r"error (\d+\.\d+) %", out)]
    assert len(errors_pct) == 7 and max(errors_pct) < 2.0, out
