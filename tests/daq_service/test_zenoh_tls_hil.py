"""Zenoh over TLS with access control: the example configuration, on loopback, with certificates
made here by openssl."""

from __future__ import annotations

import json
import subprocess
import time

import pytest
import zenoh

from daq_service.sinks.zenoh_sink import zenoh_config

from ..conftest import ROOT, free_port, wait_until

pytestmark = pytest.mark.hil


def make_pki(d):
    def ssl(*args):
        subprocess.run(["openssl", *args], check=True, capture_output=True, cwd=d)

    ssl(
        "req",
        "-x509",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        "ca.key",
        "-out",
        "ca.pem",
        "-days",
        "2",
        "-subj",
        "/CN=miri-test-ca",
    )
    ssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "server.key", "-out", "server.csr", "-subj", "/CN=localhost")
    (d / "ext.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    ssl(
        "x509",
        "-req",
        "-in",
        "server.csr",
        "-CA",
        "ca.pem",
        "-CAkey",
        "ca.key",
        "-CAcreateserial",
        "-out",
        "server.pem",
        "-days",
        "2",
        "-extfile",
        "ext.cnf",
    )


def start_from_the_example(procs, d, access_control=True):
    """The service on the example configuration, with d's certificates; and a console's configuration."""
    make_pki(d)
    port = free_port()
    text = (ROOT / "examples" / "zenoh_tls_acl.json5").read_text()
    text = text.replace("/etc/miri-daq/tls", str(d)).replace("tls/localhost:7448", f"tls/localhost:{port}")
    if not access_control:
        text = text.replace("enabled: true", "enabled: false")
    (d / "zenoh.json5").write_text(text)
    svc = procs.start(
        "run",
        "--schedule",
        "bench_ii",
        "--rate",
        "500",
        "--duration",
        "40",
        "--no-api",
        "--quiet",
        "--zenoh-config",
        str(d / "zenoh.json5"),
    )
    client_cfg = d / "client.json5"
    client_cfg.write_text(
        json.dumps(
            {
                "connect": {"endpoints": [f"tls/localhost:{port}"]},
                "transport": {"link": {"tls": {"root_ca_certificate": str(d / "ca.pem")}}},
            }
        )
    )
    return svc, port, client_cfg


def tls_console(svc, client_cfg, mode="peer"):
    def attempt():
        assert svc.poll() is None, svc.stderr.read()
        try:
            s = zenoh.open(zenoh_config([], [], client_cfg, mode=mode))
        except zenoh.ZError:  # a client refuses to open while the service is not listening yet
            return None
        if list(s.info.peers_zid()):
            return s
        s.close()
        return None

    return wait_until(attempt, timeout=30)


def test_tls_and_access_control_from_the_example(procs, tmp_path):
    svc, port, client_cfg = start_from_the_example(procs, tmp_path)
    got = []
    s = tls_console(svc, client_cfg)
    try:
        s.declare_subscriber("miri/*/measured_cf", lambda x: got.append(json.loads(x.payload.to_bytes())["seq"]))
        wait_until(lambda: len(got) > 200, timeout=10)
        replies = [r.ok for r in s.get("miri/bench/measured_cf", timeout=3) if r.ok]
        assert len(replies) == 1  # get is allowed through the access control
    finally:
        s.close()
    plain = zenoh.open(zenoh_config([], [f"tcp/127.0.0.1:{port}"]))  # no TLS: the link never comes up
    try:
        heard = []
        plain.declare_subscriber("miri/**", lambda x: heard.append(1))
        time.sleep(2)
        assert heard == [] and not list(plain.info.peers_zid())
    finally:
        plain.close()


@pytest.mark.parametrize("access_control", [True, False], ids=["access-control", "tls-only"])
def test_a_console_cannot_put_onto_the_bench_keys(procs, tmp_path, access_control):
    """Two consoles, clients of the service: one puts onto miri/bench/..., the other listens there.
    Under the example's access control the service routes none of it; with TLS alone, all of it."""
    svc, _, client_cfg = start_from_the_example(procs, tmp_path, access_control)
    writer, listener = tls_console(svc, client_cfg, "client"), tls_console(svc, client_cfg, "client")
    try:
        heard, streamed = [], []
        listener.declare_subscriber("miri/bench/command", lambda x: heard.append(x.payload.to_string()))
        listener.declare_subscriber("miri/bench/measured_cf", lambda x: streamed.append(1))
        wait_until(lambda: len(streamed) > 50, timeout=10)  # the listener is routed to, and hears the bench
        for i in range(20):
            writer.put("miri/bench/command", f"move {i}")
            time.sleep(0.02)
        time.sleep(1.0)
        assert len(heard) == (0 if access_control else 20), heard
    finally:
        writer.close()
        listener.close()
