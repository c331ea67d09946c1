"""deploy/compose.yaml without a Docker engine: validated against the code, then every service's
command run as a local process with the compose environment (the router host mapped to
127.0.0.1, the site volume to a twin suite) until collisions reach the logger."""

from __future__ import annotations

import os
import re
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import yaml

from tests.integration.conftest import free_endpoint

pytestmark = [pytest.mark.integration, pytest.mark.realtime]

REPO = Path(__file__).resolve().parents[2]
COMPOSE = REPO / "deploy" / "compose.yaml"


class _ComposeLoader(yaml.SafeLoader):
    """YAML with Compose's merge tags (``!override``, ``!reset``) read as plain values."""


for _tag in ("!override", "!reset"):
    _ComposeLoader.add_constructor(
        _tag,
        lambda loader, node: (
            loader.construct_sequence(node)
            if isinstance(node, yaml.SequenceNode)
            else loader.construct_mapping(node)
            if isinstance(node, yaml.MappingNode)
            else loader.construct_scalar(node)
        ),
    )


def _load(path: Path) -> dict[str, Any]:
    return yaml.load(path.read_text(), Loader=_ComposeLoader)  # noqa: S506 (a SafeLoader)


def _compose() -> dict[str, Any]:
    return _load(COMPOSE)


def _interpolate(value: str, env: dict[str, str]) -> str:
    return re.sub(
        r"\$\{(\w+)(?::-([^}]*))?\}", lambda m: env.get(m.group(1), m.group(2) or ""), value
    )


def _env_vars_read_by_the_code() -> set[str]:
    names: set[str] = set()
    for f in (REPO / "services").glob("*.py"):
        names |= set(re.findall(r"\"(VTWIN_[A-Z_]+)\"", f.read_text()))
    return names


def test_compose_is_consistent_with_the_code() -> None:
    from vtwin.cli import build_parser

    doc = _compose()
    services = doc["services"]
    assert {"router", "detector", "tracker", "collision", "logger"} <= set(services)
    known_env = _env_vars_read_by_the_code()
    named_volumes = set(doc.get("volumes") or {})
    router_port = None
    for name, svc in services.items():
        cmd = svc["command"]
        assert cmd[0] == "vtwin", f"{name}: command must run vtwin"
        env = {k: _interpolate(str(v), {}) for k, v in (svc.get("environment") or {}).items()}
        unknown = set(env) - known_env
        assert not unknown, f"{name}: environment variables no service reads: {unknown}"
        # The command parses, with the service's environment supplying the rest.
        old = dict(os.environ)
        try:
            os.environ.update(env)
            args = build_parser().parse_args(cmd[1:])
        finally:
            os.environ.clear()
            os.environ.update(old)
        assert args.command == cmd[1]
        mounts = []
        for vol in svc.get("volumes") or []:
            src, dst = _interpolate(vol, {}).split(":")[:2]
            mounts.append(dst)
            if not src.startswith((".", "/")):
                assert src in named_volumes, f"{name}: volume {src} is not declared"
        for key in ("VTWIN_SITE", "VTWIN_DB"):
            if key in env:
                assert any(env[key].startswith(m + "/") for m in mounts), f"{name}: {key} unmounted"
        if name == "router":
            listen = cmd[cmd.index("--listen") + 1]
            router_port = listen.rsplit(":", 1)[1]
            assert any(str(p).endswith(f":{router_port}") for p in svc["ports"])
            # No authentication on the plain router: published on the host's loopback only.
            assert all(str(p).startswith("127.0.0.1:") for p in svc["ports"]), svc["ports"]
            assert "healthcheck" in svc
        else:
            assert env["VTWIN_ZENOH_CONNECT"] == f"tcp/router:{router_port or 7447}"
            assert svc.get("restart") == "unless-stopped"
            # The healthcheck reads the file the service's main loop touches.
            check = " ".join(svc["healthcheck"]["test"])
            assert env["VTWIN_HEALTH_FILE"] in check, f"{name}: healthcheck reads another file"
    assert services["detector"]["deploy"]["replicas"] >= 1
    # The image installs the package: every folder pyproject maps to a vtwin package is copied.
    import tomllib

    dockerfile = (REPO / "deploy" / "Dockerfile").read_text()
    folders = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    for folder in folders["package-dir"].values():
        assert f"COPY {folder} ./{folder}" in dockerfile, f"the image misses {folder}/"
    assert "chown vtwin" in dockerfile and "/data" in dockerfile, "the logger's /data"
    assert "7447" in (router_port or "")


@pytest.mark.slow
def test_compose_services_run_as_local_processes_and_collisions_reach_the_logger(
    bus_suite: Path, tmp_path: Path
) -> None:
    import json

    from vtwin.services.watch import AlarmFilter, Recorder

    manifest = json.loads((bus_suite / "manifest.json").read_text())
    sid = next(s["id"] for s in manifest["scenarios"] if s["label"] == "collision")
    endpoint = free_endpoint()
    port = endpoint.rsplit(":", 1)[1]
    (tmp_path / "data").mkdir()
    interp = {"VTWIN_SITE_DIR": str(bus_suite), "VTWIN_SCENARIO": sid}

    def local(text: str) -> str:
        text = _interpolate(text, interp)
        text = text.replace("tcp/router:7447", endpoint).replace("tcp/0.0.0.0:7447", endpoint)
        return text.replace("/site/", f"{bus_suite}/").replace("/data/", f"{tmp_path}/data/")

    procs: list[subprocess.Popen[bytes]] = []
    services = _compose()["services"]

    def start(name: str) -> None:
        svc = services[name]
        env = dict(os.environ)
        env.update({k: local(str(v)) for k, v in (svc.get("environment") or {}).items()})
        if "VTWIN_HEALTH_FILE" in env:
            env["VTWIN_HEALTH_FILE"] = str(tmp_path / f"{name}-{len(procs)}.alive")
        argv = [sys.executable, "-m", "vtwin.cli", *[local(c) for c in svc["command"][1:]]]
        for _ in range((svc.get("deploy") or {}).get("replicas", 1)):
            with open(tmp_path / f"{name}-{len(procs)}.log", "wb") as log:
                procs.append(
                    subprocess.Popen(argv, env=env, stdout=log, stderr=subprocess.STDOUT, cwd=REPO)
                )

    try:
        from vtwin.services.router import wait_for_endpoint

        start("router")  # first: a client session waits until it reaches the router
        assert wait_for_endpoint(endpoint, 15)
        # A user's client on the host: the live table of vtwin/**/collision.
        with open(tmp_path / "watch.out", "wb") as out:
            procs.append(
                subprocess.Popen(
                    [sys.executable, "-m", "vtwin.cli", "watch", "--connect", endpoint],
                    stdout=out, stderr=subprocess.STDOUT, cwd=REPO,
                )
            )  # fmt: skip
        with Recorder("twin", endpoint) as rec:
            for name in ("logger", "collision", "tracker", "detector"):
                start(name)
            # The detectors loop their files in step with the clock (as in compose): wait for
            # the collision's risk to come and to clear (2 s without a message), then stop them
            # as `compose down` does.
            # Detectors join the clip wherever it is: wait for the collision itself (a risk
            # from p 0.5), which comes round every loop.
            deadline = time.time() + 90
            while time.time() < deadline and not any(
                m.p >= 0.5 for _, m in rec.collisions_since(0)
            ):
                time.sleep(0.2)

            def until_quiet(limit_s: float) -> None:  # 2 s without a collision message
                end = time.time() + limit_s
                quiet = (rec.counts()[1], time.time())
                while time.time() < end and time.time() - quiet[1] < 2.0:
                    if rec.counts()[1] != quiet[0]:
                        quiet = (rec.counts()[1], time.time())
                    time.sleep(0.1)

            until_quiet(deadline - time.time())
            for p in procs[-4:]:
                p.send_signal(signal.SIGTERM)
            for p in procs[-4:]:
                p.wait(timeout=15)
            until_quiet(20.0)  # what was under way when they stopped has gone through
            time.sleep(1.0)  # the logger's batch writer
            _, cols = rec.take()
        assert [p.returncode for p in procs[-4:]] == [0, 0, 0, 0]
        claimed = sorted(
            line.split()[5].rstrip(":")
            for f in tmp_path.glob("detector-*.log")
            for line in f.read_text().splitlines()
            if "vtwin.detector INFO camera" in line and "source" in line
        )
        assert claimed == ["cam1", "cam2", "cam3", "cam4"], "each replica claims its own camera"
        assert cols, "no collision message on vtwin/**/collision"
        assert all(p.poll() is None for p in procs[:5]), "a core service died"
        # The compose healthcheck, on each running service's own health file.
        for name in ("logger", "collision", "tracker"):
            (alive,) = tmp_path.glob(f"{name}-*.alive")
            test = services[name]["healthcheck"]["test"]
            code = test[-1].replace(services[name]["environment"]["VTWIN_HEALTH_FILE"], str(alive))
            assert subprocess.run([sys.executable, "-c", code]).returncode == 0, name
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    with sqlite3.connect(tmp_path / "data" / "collisions.sqlite") as con:
        stored = con.execute("SELECT COUNT(*) FROM collision").fetchone()[0]
    assert stored == len({(m.t, m.ids) for _, m in cols})
    rows = [r for r in (tmp_path / "watch.out").read_text().splitlines() if "/zone/" in r]
    # vtwin watch shows each pair's risk from p 0.5 (or the service's alarm) and its clearing.
    shown = AlarmFilter(0.5)
    wanted = [m for _, m in cols if shown.state(m) is not None]
    assert wanted, "the collision scenario warned"
    assert len(rows) == len(wanted), "vtwin watch printed every risk and clearing"
    assert port in endpoint


def test_the_tls_override_is_consistent_with_the_code_and_the_configs() -> None:
    """deploy/compose.tls.yaml: known env vars, commands that parse, every config it names is
    in deploy/zenoh (copied to /etc/vtwin/zenoh by the Dockerfile), and every secret a config
    or env var reads is declared and mounted into that service."""
    from vtwin.cli import build_parser

    base = _compose()["services"]
    doc = _load(REPO / "deploy" / "compose.tls.yaml")
    assert set(doc["services"]) == set(base)
    assert "COPY deploy/zenoh /etc/vtwin/zenoh" in (REPO / "deploy" / "Dockerfile").read_text()
    declared = set(doc["secrets"])
    known_env = _env_vars_read_by_the_code()
    for name, svc in doc["services"].items():
        mounted = set(svc.get("secrets") or [])
        assert mounted <= declared, f"{name}: undeclared secrets {mounted - declared}"
        env = {k: _interpolate(str(v), {}) for k, v in (svc.get("environment") or {}).items()}
        assert not set(env) - known_env, f"{name}: unknown env {set(env) - known_env}"
        cmd = svc.get("command") or base[name]["command"]
        old = dict(os.environ)
        try:
            os.environ.update(env)
            args = build_parser().parse_args(cmd[1:])
        finally:
            os.environ.clear()
            os.environ.update(old)
        cfg = args.zenoh_config or env.get("VTWIN_ZENOH_CONFIG")
        assert cfg and cfg.startswith("/etc/vtwin/zenoh/"), f"{name}: no TLS config"
        text = (REPO / "deploy" / "zenoh" / Path(cfg).name).read_text()
        needs = set(re.findall(r"/run/secrets/([\w.]+)", text))
        if "VTWIN_ZENOH_PASSWORD_FILE" in env:
            needs.add(env["VTWIN_ZENOH_PASSWORD_FILE"].removeprefix("/run/secrets/"))
        assert needs <= mounted, f"{name}: reads secrets {needs - mounted} it does not mount"
        if name != "router":
            assert env["VTWIN_ZENOH_CONNECT"].startswith("tls/router:")
            assert "VTWIN_ZENOH_USER" in env
