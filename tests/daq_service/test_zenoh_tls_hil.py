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

    ssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
        "-subj", "/CN=miri-test-ca")
    ssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "server.key", "-out", "server.csr", "-subj", "/CN=localhost")
    (d / "ext.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    ssl("x509", "-req", "-in", "server.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial", "-out",
        "server.pem", "-days", "2", "-extfile", "ext.cnf")


def test_tls_and_access_control_from_the_example(procs, tmp_path):
    make_pki(tmp_path)
    port = free_port()
    text = (ROOT / "examples" / "zenoh_tls_acl.json5").read_text()
    text = text.replace("/etc/miri-daq/tls", str(tmp_path)).replace("tls/localhost:7448", f"tls/localhost:{port}")
    cfg = tmp_path / "zenoh.json5"
    cfg.write_text(text)
    svc = procs.start("run", "--rate", "500", "--duration", "40", "--no-api", "--quiet", "--zenoh-config", str(cfg))

    client_cfg = tmp_path / "client.json5"
    client_cfg.write_text(json.dumps({"connect": {"endpoints": [f"tls/localhost:{port}"]},
                                      "transport": {"link": {"tls": {"root_ca_certificate": str(tmp_path / "ca.pem")}}}}))
    got = []

    def tls_session():
        assert svc.poll() is None, svc.stderr.read()
        s = zenoh.open(zenoh_config([], [], client_cfg))
        if list(s.info.peers_zid()):
            return s
        s.close()
        return None

    s = wait_until(tls_session, timeout=30)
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
