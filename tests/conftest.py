"""Options, markers and the split of the suite over three test workers (``-n 3``).

Tests marked ``realtime`` pace services in real time (live pipelines, fault injection, the
demo, the benches). Under pytest-xdist they all go to one worker, one at a time, at normal
priority; every other test goes to one of two more workers, which lower their own CPU and
disk priority (nice 19, in a scheduler autogroup of their own where the kernel has them; the
idle I/O class, where the disk's scheduler honours it), so the live tests see an almost idle
machine while the offline ones use what they leave (on two cores: the live tests mostly wait
on the clock, so two offline workers fill what one would leave idle). Without ``-n``
everything runs in one process as before.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import subprocess
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from hypothesis import settings

# No wall-clock bound in a test: the offline worker runs niced beside live pipelines.
settings.register_profile("vtwin", deadline=None)
settings.load_profile("vtwin")

REALTIME_GROUP = "realtime"
BATCH_GROUPS = ("batch-0", "batch-1")
# The Docker test's engine waits for the debootstrap its first live test starts in the
# background (tests/docker_engine.py): last among the live tests, it finds it done.
DOCKER_TESTS = "tests.integration.test_docker"
LIVE_LAST = (DOCKER_TESTS,)


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--run-slow", action="store_true", default=False, help="also run tests marked slow"
    )


def _module_fixtures(item: pytest.Item) -> bool:
    info = getattr(item, "_fixtureinfo", None)
    return info is not None and any(
        d.scope == "module" for defs in info.name2fixturedefs.values() for d in defs
    )


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    run_slow = config.getoption("--run-slow")
    # The live tests are one group; the others are shared out over two, balanced by a rough
    # cost (a slow test as ten quick ones), a module whole where it has module fixtures.
    load = [0, 0]
    module_group: dict[object, int] = {}
    group: dict[int, str] = {}
    for item in items:
        if "realtime" in item.keywords:
            group[id(item)] = REALTIME_GROUP
        else:
            lighter = int(load[1] < load[0])
            g = module_group.setdefault(item.module, lighter) if _module_fixtures(item) else lighter
            load[g] += 10 if run_slow and "slow" in item.keywords else 1
            group[id(item)] = BATCH_GROUPS[g]
        item.add_marker(pytest.mark.xdist_group(group[id(item)]))
    # Each group runs in collection order on its worker. The live worker and the second batch
    # worker start with the modules that do not need the bus suite while the first batch
    # worker starts with those that do, building it (shared_build).
    first: dict[object, int] = {}
    needs_suite: set[object] = set()
    for i, item in enumerate(items):
        first.setdefault(item.module, i)
        if "bus_suite" in getattr(item, "fixturenames", ()):
            needs_suite.add(item.module)

    def order(item: pytest.Item) -> tuple[bool, bool, int]:
        suite_first = group[id(item)] == BATCH_GROUPS[0]
        last = item.module is not None and item.module.__name__ in LIVE_LAST
        return (suite_first != (item.module in needs_suite), last, first[item.module])

    items.sort(key=order)
    if run_slow:
        return
    skip = pytest.mark.skip(reason="slow: pass --run-slow (CI does)")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


_lowered = False


def _lower_priority() -> None:
    """This worker and everything it starts yield the CPU and the disk to the live worker."""
    global _lowered
    if _lowered:
        return
    _lowered = True
    # With autogroups, nice only ranks processes of one session: take a session of our own
    # and lower that too, so processes the live tests start in sessions of theirs (dockerd)
    # still come first.
    autogroup = Path("/proc/sys/kernel/sched_autogroup_enabled")
    if autogroup.is_file() and autogroup.read_text().strip() == "1":
        with contextlib.suppress(OSError):
            os.setsid()
            Path("/proc/self/autogroup").write_text("19")
    os.nice(19 - os.nice(0))
    with contextlib.suppress(OSError):
        subprocess.run(["ionice", "-c", "3", "-p", str(os.getpid())], check=False)


def pytest_runtest_setup(item: pytest.Item) -> None:
    if os.environ.get("PYTEST_XDIST_WORKER") and "realtime" not in item.keywords:
        _lower_priority()


def shared_build(factory: pytest.TempPathFactory, name: str, build: Callable[[Path], None]) -> Path:
    """``build(folder)`` run once for the whole run: under xdist the first worker to ask builds
    it while a second waits on a lock, then both use the same folder."""
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        out = factory.mktemp(name)
        build(out)
        return out
    root = factory.getbasetemp().parent  # this run's folder, shared by its workers
    out, done = root / name, root / f"{name}.done"
    with _locked(root / f"{name}.lock"):
        if not done.exists():
            out.mkdir(exist_ok=True)
            build(out)
            done.touch()
    return out


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    with open(path, "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)
