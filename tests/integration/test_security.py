"""Zenoh TLS and user/password authentication with the committed example configs
(deploy/zenoh/*-tls.json5): the pipeline runs with both on, and a client with wrong
credentials is refused."""

from __future__ import annotations

import json
import os
import shutil
import sqlite3
import subprocess
import time
from pathlib import Path

import pytest
import zenoh

from tests.integration.conftest import free_endpoint

pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.realtime]

REPO = Path(__file__).resolve().parents[2]
PASSWORD = "correct horse battery"


def make_secrets(out: Path) -> Path:
    """A throw-away CA, a router certificate for localhost and the users file (openssl CLI)."""
    out.mkdir(parents=True, exist_ok=True)

    def ssl(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=out, check=True, capture_output=True)

    ssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem",
        "-days", "2", "-subj", "/CN=vtwin test CA")  # fmt: skip
    ssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "router.key", "-out", "router.csr",
        "-subj", "/CN=localhost")  # fmt: skip
    (out / "san.cnf").write_text("subjectAltName=DNS:localhost,DNS:router,IP:127.0.0.1\n")
    ssl("x509", "-req", "-in", "router.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
        "-CAcreateserial", "-out", "router.pem", "-days", "2", "-extfile", "san.cnf")  # fmt: skip
    (out / "users").write_text(f"vtwin:{PASSWORD}\n")
    (out / "vtwin.password").write_text(PASSWORD + "\n")
    return out


def local_config(name: str, secrets: Path, endpoint: str, out: Path) -> Path:
    """A committed config with its secrets and endpoints mapped to this test's."""
    text = (REPO / "deploy" / "zenoh" / name).read_text()
    text = text.replace("/run/secrets/", f"{secrets}/")
    text = text.replace("tls/0.0.0.0:7447", endpoint).replace("tls/router:7447", endpoint)
    path = out / name
    path.write_text(text)
    return path


def test_pipeline_runs_over_tls_with_authentication_and_wrong_credentials_are_refused(
    bus_suite: Path, tmp_path: Path
) -> None:
    if shutil.which("openssl") is None:
        pytest.skip("the openssl command is needed to make the test's certificates")
    from vtwin.services.bus import ZenohOptions
    from vtwin.services.router import wait_for_endpoint
    from vtwin.services.up import ProcessGroup
    from vtwin.services.watch import Recorder

    secrets = make_secrets(tmp_path / "secrets")
    endpoint = "tls/localhost:" + free_endpoint().rsplit(":", 1)[1]
    router_cfg = local_config("router-tls.json5", secrets, endpoint, tmp_path)
    client_cfg = local_config("client-tls.json5", secrets, endpoint, tmp_path)
    base = {k: v for k, v in os.environ.items() if not k.startswith("VTWIN_ZENOH_")}
    client_env = {
        **base,
        "VTWIN_ZENOH_CONFIG": str(client_cfg),
        "VTWIN_ZENOH_USER": "vtwin",
        "VTWIN_ZENOH_PASSWORD_FILE": str(secrets / "vtwin.password"),
    }
    routers = ProcessGroup(base, tmp_path / "logs")
    services = ProcessGroup(client_env, tmp_path / "logs")
    site = str(bus_suite / "site.yaml")
    manifest = json.loads((bus_suite / "manifest.json").read_text())
    sid = next(s["id"] for s in manifest["scenarios"] if s["label"] == "collision")
    db = tmp_path / "log.sqlite"
    good = ZenohOptions(
        connect=(),
        config_file=client_cfg,
        user="vtwin",
        password_file=secrets / "vtwin.password",
    )
    wrong_pw = tmp_path / "wrong.password"
    wrong_pw.write_text("guess\n")

    def try_open(opts: ZenohOptions) -> bool:
        cfg = opts.to_config()
        cfg.insert_json5("connect/timeout_ms", "3000")
        cfg.insert_json5("connect/exit_on_failure", "true")
        try:
            zenoh.open(cfg).close()
        except zenoh.ZError:
            return False
        return True

    try:
        routers.start("router", ["router", "--zenoh-config", str(router_cfg)])
        assert wait_for_endpoint(endpoint, 15)
        services.start("logger", ["logger", "--db", str(db), "--site", site])
        services.start("collision", ["collision", "--site", site])
        services.start("tracker", ["tracker", "--site", site])
        with Recorder("twin", good) as rec:
            rec.wait_for_services(("tracker", "collision", "logger"))
            start = f"{time.time() + 3.0:.3f}"
            for k in range(1, 5):
                src = str(bus_suite / sid / f"cam{k}.mp4")
                services.start(
                    f"detector-cam{k}",
                    ["detector", "--site", site, "--camera", f"cam{k}", "--source", src,
                     "--start-at", start],
                    role="detector",
                )  # fmt: skip
            # Refused while the pipeline runs: a wrong password, an unknown user, no password.
            refused = {
                "wrong password": not try_open(
                    ZenohOptions(
                        connect=(), config_file=client_cfg, user="vtwin", password_file=wrong_pw
                    )
                ),
                "unknown user": not try_open(
                    ZenohOptions(
                        connect=(),
                        config_file=client_cfg,
                        user="eve",
                        password_file=secrets / "vtwin.password",
                    )
                ),  # fmt: skip
                "no credentials": not try_open(ZenohOptions(connect=(), config_file=client_cfg)),
            }
            accepted = try_open(good)
            deadline = time.time() + 60
            while services.running("detector") and time.time() < deadline:
                time.sleep(0.2)
            time.sleep(1.5)
            _, cols = rec.take()
    finally:
        services.stop_all()
        routers.stop_all()
    assert refused == {k: True for k in refused}, refused
    assert accepted, "the right credentials were refused"
    assert [c.proc.returncode for c in services.children if c.role == "detector"] == [0] * 4
    assert cols, "no collision message over TLS"
    with sqlite3.connect(db) as con:
        stored = set(con.execute("SELECT t, a, b FROM collision").fetchall())
    assert stored == {(m.t, *m.ids) for _, m in cols}
    print(f"over TLS with auth: {len(cols)} collision messages received, {len(stored)} stored")
