"""deploy/compose.yaml as written, with a real Docker engine and Compose v2: the image built
from deploy/Dockerfile, the stack up with 4 detectors on a twin site, collision messages at a
subscriber on the host and stored by the logger, the logger container killed and started again
with nothing lost, then everything taken down (containers, network, volume, the daemon the test
started); and the same with compose.tls.yaml on top (TLS, a user per service, the router's
access control). The image is built once for both. See tests/docker_engine.py for where the
engine and the base image come from."""

from __future__ import annotations

import json
import os
import shutil
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.docker_engine import Engine, Unavailable, docker_engine, ensure_base_image

pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.realtime]

REPO = Path(__file__).resolve().parents[2]
COMPOSE = REPO / "deploy" / "compose.yaml"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _readable_copy(suite: Path, dest: Path) -> Path:
    """The site folder as a user's would be: readable by the image's user (pytest's own
    folders are private to root)."""
    shutil.copytree(suite, dest)
    for p in [dest, *dest.rglob("*")]:
        p.chmod(0o755 if p.is_dir() else 0o644)
    dest.parent.chmod(0o755)
    return dest


@pytest.fixture(scope="module")
def engine(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Engine]:
    """A Docker engine this module starts, with the image built from deploy/Dockerfile once
    for its tests; stopped afterwards, its folders gone (no mount left behind either)."""
    try:
        engine_cm = docker_engine()
        eng: Engine = engine_cm.__enter__()
    except Unavailable as e:
        pytest.skip(f"no Docker engine: {e}")
    try:
        ensure_base_image(eng, tmp_path_factory.mktemp("base"))
        eng.docker(
            "build", "--network", "host", "-f", str(REPO / "deploy" / "Dockerfile"),
            "-t", "vtwin:latest", str(REPO), timeout=900,
        )  # fmt: skip
        yield eng
    finally:
        engine_cm.__exit__(None, None, None)
    if "DOCKER_HOST" in eng.env:
        root = Path(eng.env["DOCKER_HOST"].removeprefix("unix://")).parent
        assert not root.exists(), f"{root} left behind"


def _wait(cond: object, timeout: float, what: str) -> None:
    assert callable(cond)
    deadline = time.time() + timeout
    while not cond():
        if time.time() > deadline:
            raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(0.25)


def test_compose_up_on_a_real_engine_stores_every_collision_message_across_a_logger_restart(
    engine: Engine, bus_suite: Path, tmp_path: Path
) -> None:
    from vtwin.services.bus import ZenohOptions
    from vtwin.services.history import query_history
    from vtwin.services.watch import Recorder

    project = f"vtwin-test-{os.getpid()}"
    files = [COMPOSE]
    try:
        manifest = json.loads((bus_suite / "manifest.json").read_text())
        sid = next(s["id"] for s in manifest["scenarios"] if s["label"] == "collision")
        port = _free_port()
        site_dir = _readable_copy(bus_suite, tmp_path / "open" / "site")
        env = {"VTWIN_SITE_DIR": str(site_dir), "VTWIN_SCENARIO": sid, "VTWIN_HOST_PORT": str(port)}
        endpoint = f"tcp/127.0.0.1:{port}"
        engine.compose(project, files, "up", "-d", "--no-build", "--scale", "detector=4", env=env)
        # The plain router is published on the host's loopback only.
        published = engine.compose(project, files, "port", "router", "7447", env=env).split()
        assert published == [f"127.0.0.1:{port}"], published

        with Recorder("twin", endpoint) as rec:
            rec.wait_for_services(("tracker", "collision", "logger"), timeout=120)
            _wait(lambda: rec.counts()[1] > 0, 150, "a collision message on the host")
            engine.compose(project, files, "kill", "logger", env=env)
            down_from = rec.counts()[1]
            # Down until more messages went by (the scenario loops, in step across cameras).
            _wait(lambda: rec.counts()[1] > down_from + 5, 60, "messages while the logger is down")
            engine.compose(project, files, "start", "logger", env=env)
            missed = rec.counts()[1] - down_from
            back = rec.counts()[1]
            _wait(lambda: rec.counts()[1] > back + 5, 60, "messages after the restart")
            time.sleep(2.0)
            _, cols = rec.take()
            time.sleep(2.0)  # the logger's batch writer
            rows = query_history("twin", ZenohOptions("client", (endpoint,)), {}, timeout=20)
        logs = engine.compose(project, files, "logs", "detector", env=env)
        claimed = sorted(
            {line.split("camera ")[1].split(":")[0] for line in logs.splitlines()
             if "vtwin.detector INFO camera" in line and "source" in line}
        )  # fmt: skip
        assert claimed == ["cam1", "cam2", "cam3", "cam4"], "each replica claims its own camera"
        ps = engine.compose(project, files, "ps", "--format", "json", env=env)
        states = [json.loads(line) for line in ps.splitlines() if line.strip().startswith("{")]
        assert len(states) == 8 and all(s["State"] == "running" for s in states), states
        sent = {(round(m.t, 6), m.ids) for _, m in cols}
        stored = [(round(r["t"], 6), tuple(r["ids"])) for r in rows]
        assert len(stored) == len(set(stored)), "a message stored twice"
        lost = sent - set(stored)
        assert not lost, f"lost {len(lost)} of {len(sent)} ({missed} published while down)"
        print(f"published {len(sent)}, stored {len(stored)}, {missed} while the logger was down")
    finally:
        engine.compose(project, files, "down", "-v", "--remove-orphans", "-t", "5",
                       env={"VTWIN_SITE_DIR": str(tmp_path)}, check=False)  # fmt: skip
        left = engine.docker("ps", "-aq", "--filter", f"label=com.docker.compose.project={project}")
    assert not left.strip(), "containers left after compose down"


def test_compose_with_tls_and_access_control_runs_and_refuses_a_forged_collision(
    engine: Engine, bus_suite: Path, tmp_path: Path
) -> None:
    """compose.yaml + compose.tls.yaml as written: TLS, a user per service and the router's
    access control from the site file. A viewer on the host gets the collision messages and
    the history; a collision message forged with the detectors' credentials is stored
    nowhere."""
    if shutil.which("openssl") is None:
        pytest.skip("the openssl command is needed to make the test's certificates")
    from tests.integration.test_security import local_config, make_secrets
    from vtwin.common.messages import CollisionMessage, encode
    from vtwin.services.bus import ZenohOptions, open_session
    from vtwin.services.history import query_history
    from vtwin.services.watch import Recorder

    project = f"vtwin-tls-{os.getpid()}"
    files = [COMPOSE, REPO / "deploy" / "compose.tls.yaml"]
    secrets = make_secrets(tmp_path / "open" / "secrets")
    with (secrets / "users").open("a") as users:  # a user per service, as README makes them
        for u in ("detector", "tracker", "collision", "logger", "viewer"):
            (secrets / f"{u}.password").write_text(f"pw-of-{u}\n")
            users.write(f"{u}:pw-of-{u}\n")
    for p in [secrets, *secrets.iterdir()]:  # readable by the image's user
        p.chmod(0o755 if p.is_dir() else 0o644)
    try:
        manifest = json.loads((bus_suite / "manifest.json").read_text())
        sid = next(s["id"] for s in manifest["scenarios"] if s["label"] == "collision")
        port = _free_port()
        site_dir = _readable_copy(bus_suite, tmp_path / "open" / "site")
        env = {"VTWIN_SITE_DIR": str(site_dir), "VTWIN_SCENARIO": sid,
               "VTWIN_HOST_PORT": str(port), "VTWIN_SECRETS_DIR": str(secrets)}  # fmt: skip
        engine.compose(project, files, "up", "-d", "--no-build", "--scale", "detector=4", env=env)
        endpoint = f"tls/localhost:{port}"
        client_cfg = local_config("client-tls.json5", secrets, endpoint, tmp_path)

        def as_user(u: str) -> ZenohOptions:
            return ZenohOptions(connect=(), config_file=client_cfg, user=u,
                                password_file=secrets / f"{u}.password")  # fmt: skip

        with Recorder("twin", as_user("viewer")) as rec:
            try:
                rec.wait_for_services(("tracker", "collision", "logger"), timeout=120)
            except RuntimeError:
                print(engine.compose(project, files, "logs", env=env)[-6000:])
                raise
            _wait(lambda: rec.counts()[1] > 0, 150, "a collision message on the host")
            forged = CollisionMessage(time.time(), (900, 901), 0.99, 1, 1, ("x", "y"),
                                      (0.0, 0.0), 0.5, "A")  # fmt: skip
            with open_session(as_user("detector")) as forger:
                forger.put("vtwin/twin/zone/A/collision", encode(forged))
            seen = rec.counts()[1]
            _wait(lambda: rec.counts()[1] > seen + 5, 60, "messages after the forgery")
            time.sleep(2.0)
            _, cols = rec.take()
            time.sleep(2.0)  # the logger's batch writer
            rows = query_history("twin", as_user("viewer"), {}, timeout=20)
        logs = engine.compose(project, files, "logs", env=env)
        sent = {(round(m.t, 6), m.ids) for _, m in cols}
        stored = {(round(r["t"], 6), tuple(r["ids"])) for r in rows}
        assert sent and not sent - stored, f"lost {len(sent - stored)} of {len(sent)}"
        assert all(ids != (900, 901) for _, ids in sent | stored), "the forgery went through"
        assert "Traceback" not in logs, logs[-3000:]
        print(f"TLS + access control in compose: {len(sent)} received on the host, all stored;"
              " the forged collision reached no one")  # fmt: skip
    finally:
        engine.compose(project, files, "down", "-v", "--remove-orphans", "-t", "5",
                       env={"VTWIN_SITE_DIR": str(tmp_path),
                            "VTWIN_SECRETS_DIR": str(secrets)}, check=False)  # fmt: skip
        left = engine.docker("ps", "-aq", "--filter", f"label=com.docker.compose.project={project}")
    assert not left.strip(), "containers left after compose down"
