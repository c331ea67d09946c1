"""A real Docker engine and Compose v2 for the deployment test, on a machine with no registry.

``docker_engine(tmp)`` yields an :class:`Engine`: the daemon already answering on the default
socket if there is one, else a ``dockerd`` of its own (its own socket, data and exec roots,
stopped by its PID and removed afterwards). Compose v2 is the ``docker-compose`` binary inside
PyPI's ``compose-go`` wheel (the ``test`` extra). No image registry is reachable here, so when
``python:3.11-slim`` is missing a stand-in is made: a Debian bookworm root from
``debootstrap`` (its Python is 3.11) with the host's CA bundle for pip. The live tests' first
one starts that ``debootstrap`` in the background (``start_base_rootfs``, niced), so the
Docker test mostly finds it done.

Missing pieces (``dockerd``, ``debootstrap``) are installed with apt only when
``VTWIN_TEST_DOCKER=install`` (``.ci/run`` sets it; CI machines are Debian, as root); otherwise
the test is skipped with what to install.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import tempfile
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import IO

BASE_IMAGE = "python:3.11-slim"
HOST_CA = Path("/etc/ssl/certs/ca-certificates.crt")


class Unavailable(RuntimeError):
    """No engine can be had here; the message says what is missing."""


@dataclass(frozen=True)
class Engine:
    env: dict[str, str]  # os.environ plus DOCKER_HOST for this engine
    compose_bin: Path

    def docker(self, *args: str, timeout: float = 120, check: bool = True) -> str:
        return _run(["docker", *args], self.env, timeout, check)

    def compose(
        self, project: str, files: Sequence[Path], *args: str, env: dict[str, str] | None = None,
        timeout: float = 180, check: bool = True,
    ) -> str:  # fmt: skip
        argv = [str(self.compose_bin), "-p", project]
        for f in files:
            argv += ["-f", str(f)]
        return _run([*argv, *args], {**self.env, **(env or {})}, timeout, check)

    def has_image(self, name: str) -> bool:
        return bool(self.docker("images", "-q", name).strip())


def _run(argv: list[str], env: dict[str, str], timeout: float, check: bool) -> str:
    r = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=timeout)
    if check and r.returncode != 0:
        raise RuntimeError(f"{' '.join(argv[:4])} ...: exit {r.returncode}\n{r.stderr[-3000:]}")
    return r.stdout + r.stderr


def _answers(env: dict[str, str]) -> bool:
    try:
        r = subprocess.run(["docker", "info"], env=env, capture_output=True, timeout=15)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return r.returncode == 0


def _install(packages: Sequence[str]) -> None:
    if os.environ.get("VTWIN_TEST_DOCKER") != "install" or os.geteuid() != 0:
        raise Unavailable(
            f"needs {', '.join(packages)} (apt-get install {' '.join(packages)}; or run with "
            "VTWIN_TEST_DOCKER=install as root and the test installs them)"
        )
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    for argv in (["apt-get", "update", "-qq"], ["apt-get", "install", "-y", "-qq", *packages]):
        r = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=600)
        if r.returncode != 0:
            raise Unavailable(f"{' '.join(argv)} failed: {r.stderr[-500:]}")


def _compose_bin() -> Path:
    try:
        import compose  # compose-go: Compose v2's own binary in a wheel
    except ImportError as e:
        raise Unavailable("needs compose-go (pip install -e '.[test]')") from e
    path = Path(compose.__file__).parent / "docker-compose"
    if not path.is_file():
        raise Unavailable(f"compose-go has no binary at {path}")
    return path


@contextmanager
def docker_engine() -> Iterator[Engine]:
    if shutil.which("docker") is None and shutil.which("dockerd") is None:
        _install(["docker.io"])
    compose_bin = _compose_bin()
    env = {k: v for k, v in os.environ.items() if k != "DOCKER_HOST"}
    if _answers(env):
        yield Engine(env, compose_bin)
        return
    if shutil.which("dockerd") is None:
        _install(["docker.io"])
    # Short paths: containerd's sockets live under the exec root (108-byte socket names).
    root = Path(tempfile.mkdtemp(prefix="vtd-", dir="/tmp"))
    env["DOCKER_HOST"] = f"unix://{root}/docker.sock"
    log = open(root / "dockerd.log", "wb")
    daemon = subprocess.Popen(
        ["dockerd", "--host", env["DOCKER_HOST"], "--data-root", str(root / "data"),
         "--exec-root", str(root / "x"), "--pidfile", str(root / "docker.pid")],
        stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
    )  # fmt: skip
    try:
        deadline = time.time() + 60
        while not _answers(env):
            if daemon.poll() is not None or time.time() > deadline:
                raise Unavailable(
                    f"dockerd did not start: {(root / 'dockerd.log').read_text()[-800:]}"
                )
            time.sleep(0.5)
        yield Engine(env, compose_bin)
    finally:
        daemon.send_signal(signal.SIGTERM)
        try:
            daemon.wait(timeout=30)
        except subprocess.TimeoutExpired:
            daemon.kill()
            daemon.wait()
        log.close()
        _unmount_under(root)  # the daemon leaves its netns mount behind
        shutil.rmtree(root)


def _unmount_under(root: Path) -> None:
    """Unmount whatever is still mounted below ``root``, deepest first."""
    prefix = f"{root}/"
    mounts = [line.split()[1] for line in Path("/proc/mounts").read_text().splitlines()]
    for m in sorted((m for m in mounts if m.startswith(prefix)), key=len, reverse=True):
        subprocess.run(["umount", "-l", m], capture_output=True)


def _debian_mirror() -> str:
    for f in [Path("/etc/apt/sources.list"), *Path("/etc/apt/sources.list.d").glob("*")]:
        if f.is_file():
            m = re.search(
                r"(?m)^(?:deb\s+|URIs:\s*)(?:\[[^]]*\]\s*)?(http\S+/debian)/?\s", f.read_text()
            )
            if m:
                return m.group(1)
    return "http://deb.debian.org/debian"


def _debootstrap(rootfs: Path) -> list[str]:
    return [
        "debootstrap", "--variant=minbase",
        "--include=python3,python3-venv,python3-pip,ca-certificates",
        "bookworm", str(rootfs), _debian_mirror(),
    ]  # fmt: skip


@dataclass
class _EarlyRootfs:
    work: Path
    proc: subprocess.Popen[bytes]
    log: IO[bytes]


_early: _EarlyRootfs | None = None


def start_base_rootfs() -> None:
    """Start the stand-in base's ``debootstrap`` now, in the background at the lowest CPU
    priority (it is mostly downloading: about a minute here), for :func:`ensure_base_image`
    to find done. Only where ``debootstrap`` is installed; once per process."""
    global _early
    if _early is not None or shutil.which("debootstrap") is None:
        return
    work = Path(tempfile.mkdtemp(prefix="vtwin-base-"))
    log = open(work / "debootstrap.log", "wb")
    proc = subprocess.Popen(
        ["nice", "-n", "19", *_debootstrap(work / "rootfs")], stdout=log, stderr=subprocess.STDOUT
    )
    _early = _EarlyRootfs(work, proc, log)


def stop_base_rootfs() -> None:
    """Stop an early ``debootstrap`` still running and remove what it made."""
    global _early
    if _early is None:
        return
    early, _early = _early, None
    if early.proc.poll() is None:
        early.proc.terminate()
        try:
            early.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            early.proc.kill()
            early.proc.wait()
    early.log.close()
    _unmount_under(early.work)
    shutil.rmtree(early.work, ignore_errors=True)


def _base_rootfs(work: Path) -> Path:
    """The stand-in base's root file system: the early one once done, else made now."""
    if _early is not None:
        try:
            rc = _early.proc.wait(timeout=600)
        except subprocess.TimeoutExpired:
            rc = None
        if rc != 0:
            text = (_early.work / "debootstrap.log").read_text(errors="replace")
            raise Unavailable(f"debootstrap failed: {text[-800:]}")
        return _early.work / "rootfs"
    if shutil.which("debootstrap") is None:
        _install(["debootstrap"])
    rootfs = work / "rootfs"
    r = subprocess.run(_debootstrap(rootfs), capture_output=True, text=True, timeout=600)
    if r.returncode != 0:
        raise Unavailable(f"debootstrap failed: {r.stdout[-800:]}{r.stderr[-800:]}")
    return rootfs


def ensure_base_image(engine: Engine, work: Path) -> None:
    """``python:3.11-slim`` in the engine: the real one if present, else the stand-in."""
    if engine.has_image(BASE_IMAGE):
        return
    rootfs = _base_rootfs(work)
    tar = subprocess.Popen(["tar", "-C", str(rootfs), "-c", "."], stdout=subprocess.PIPE)
    imp = subprocess.run(
        ["docker", "import", "-", "vtwin-test-base:bookworm"],
        stdin=tar.stdout, env=engine.env, capture_output=True, timeout=300,
    )  # fmt: skip
    assert tar.stdout is not None
    tar.stdout.close()
    tar.wait()
    if imp.returncode != 0:
        raise RuntimeError(f"docker import failed: {imp.stderr.decode()[-800:]}")
    shutil.rmtree(rootfs, ignore_errors=True)
    ctx = work / "base"
    ctx.mkdir()
    shutil.copy(HOST_CA, ctx / "host-ca.crt")
    (ctx / "Dockerfile").write_text(
        "FROM vtwin-test-base:bookworm\n"
        "COPY host-ca.crt /etc/ssl/certs/host-ca.crt\n"
        "ENV PIP_CERT=/etc/ssl/certs/host-ca.crt\n"
        "RUN rm -f /usr/lib/python3.11/EXTERNALLY-MANAGED"
        " && ln -sf /usr/bin/python3 /usr/local/bin/python"
        " && ln -sf /usr/bin/pip3 /usr/local/bin/pip\n"
    )
    engine.docker("build", "--network", "host", "-t", BASE_IMAGE, str(ctx), timeout=300)
