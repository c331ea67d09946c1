"""A second host on this machine: a network namespace joined to this one by a veth pair (the
scale bench's two-host case and the tests of a camera on another host). Needs root and
iproute2."""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
from collections.abc import Iterator

__all__ = ["NamespaceUnavailable", "veth_namespace"]


class NamespaceUnavailable(RuntimeError):
    """No namespace can be made here (not root, no iproute2, or the kernel refuses)."""


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


@contextlib.contextmanager
def veth_namespace(prefix: str, subnet: int) -> Iterator[tuple[str, str, str, str]]:
    """``(netns, host veth, host address, netns address)``: a namespace named after
    ``prefix`` and this process, a /30 of ``10.<subnet>.x.0`` between the two ends; removed
    afterwards. Cut the link with ``ip link set <host veth> down``."""
    if shutil.which("ip") is None:
        raise NamespaceUnavailable("network namespaces: the 'ip' command (iproute2) is missing")
    if os.geteuid() != 0:
        raise NamespaceUnavailable("network namespaces: creating one needs root")
    tag = f"{os.getpid() % 10000}"
    ns, host_if, ns_if = f"{prefix}-{tag}", f"{prefix[:3]}h{tag}", f"{prefix[:3]}c{tag}"
    octet = 1 + os.getpid() % 250
    host_ip, ns_ip = f"10.{subnet}.{octet}.1", f"10.{subnet}.{octet}.2"
    try:
        _ip("netns", "add", ns)
    except subprocess.CalledProcessError as e:
        raise NamespaceUnavailable(f"network namespaces not available: {e.stderr.strip()}") from e
    try:
        _ip("link", "add", host_if, "type", "veth", "peer", "name", ns_if)
        _ip("link", "set", ns_if, "netns", ns)
        _ip("addr", "add", f"{host_ip}/30", "dev", host_if)
        _ip("link", "set", host_if, "up")
        _ip("netns", "exec", ns, "ip", "addr", "add", f"{ns_ip}/30", "dev", ns_if)
        _ip("netns", "exec", ns, "ip", "link", "set", ns_if, "up")
        _ip("netns", "exec", ns, "ip", "link", "set", "lo", "up")
        yield ns, host_if, host_ip, ns_ip
    finally:
        subprocess.run(["ip", "link", "del", host_if], capture_output=True)
        subprocess.run(["ip", "netns", "del", ns], capture_output=True)
