"""Private network namespaces for the udp_multicast transport.

python-can's ``udp_multicast`` interface lets separate processes share one CAN bus on a
kernel without SocketCAN. Multicast must never reach a real network, so the project only
uses it inside a private network namespace (``unshare -n``) whose one interface is ``lo``,
with the multicast range routed to ``lo``::

    unshare -n -- sh -c 'ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec "$@"' ...

Facts about python-can's udp_multicast bus (4.6) that callers must know:

* kwargs: ``channel`` (the multicast group, IPv4 ``224.0.0.0/4`` or IPv6 ``ff00::/8``),
  ``port``, ``hop_limit`` (IPv4 TTL / IPv6 hops) and ``fd`` (CAN FD; default True).
  ``receive_own_messages=True`` raises ``CanInterfaceNotImplementedError``.
* It needs ``msgpack`` (the ``python-can[multicast]`` extra), else opening the bus raises
  ``CanInterfaceNotImplementedError("msgpack not installed")``.
* Every node receives its own frames back (the kernel loops multicast back to the sending
  host, IP_MULTICAST_LOOP is on): receivers must filter their own frames out, for example
  by arbitration id (a node knows which ids it transmits).
* Frames sent before a receiver has joined the group are lost: start receivers first.
"""

from __future__ import annotations

from bus_tools.errors import MooseHilError

import functools
import logging
import os
import shutil
import socket
import subprocess

log = logging.getLogger(__name__)

#: Environment marker set by :func:`private_netns_command` for the processes it starts.
NETNS_ENV = "MOOSE_HIL_NETNS"

#: Multicast group used as the bus (administratively scoped; python-can's IPv4 default).
UDP_MULTICAST_GROUP = "239.74.163.2"
#: UDP port of the bus (python-can's default).
UDP_MULTICAST_PORT = 43113

_SETUP_SCRIPT = (
    '{ip} link set lo up && {ip} route add 224.0.0.0/4 dev lo && '
    'export {env}=1 && exec "$@"'
)


class NetnsError(MooseHilError, RuntimeError):
    """A private network namespace is needed but not there (or cannot be made)."""


def _which(name: str) -> str:
    """Absolute path of a system tool (also searching the sbin folders), else the bare name."""
    path = os.environ.get("PATH", "") + ":/usr/local/sbin:/usr/sbin:/sbin:/usr/bin:/bin"
    return shutil.which(name, path=path) or name


def interfaces() -> list[str]:
    """Names of the network interfaces of the calling process's network namespace.

    Uses ``if_nameindex`` (netlink), not ``/sys/class/net``: sysfs shows the interfaces of
    the namespace that mounted it, not necessarily of the current one.
    """
    return [name for _, name in socket.if_nameindex()]


def non_private_interfaces(names: list[str] | None = None) -> list[str]:
    """The interfaces that make this network namespace non-private: every one but ``lo``."""
    return [name for name in (interfaces() if names is None else names) if name != "lo"]


def in_private_netns() -> bool:
    """True when ``lo`` is the only network interface here: nothing sent can leave the machine.

    Decided by the interfaces alone, whoever made the namespace (``moose-hil run``'s own
    re-exec, or a user's ``unshare -n``). ``MOOSE_HIL_NETNS=1`` (set by
    :func:`private_netns_command`) is only a hint: with other interfaces present it is ignored
    and a warning names them.
    """
    names = interfaces()
    others = non_private_interfaces(names)
    if others:
        if os.environ.get(NETNS_ENV) == "1":
            log.warning("%s=1 but the namespace has interfaces %s: not private", NETNS_ENV,
                        ", ".join(others))
        return False
    if "lo" not in names:
        return False
    return True


def require_private_netns() -> None:
    """Raise :class:`NetnsError` unless ``lo`` is the only interface here.

    Call it before opening a udp_multicast bus so that no multicast ever reaches a real
    network interface.
    """
    if not in_private_netns():
        raise NetnsError(
            "udp_multicast is only used inside a private network namespace, one whose only "
            f"interface is lo (here also: {', '.join(non_private_interfaces()) or 'no lo'}); "
            "as root: unshare -n -- sh -c 'ip link set lo up && ip route add 224.0.0.0/4 dev "
            "lo && exec \"$@\"' sh COMMAND... (or `moose-hil run`, which does it itself)"
        )


def private_netns_command(argv: list[str]) -> list[str]:
    """The command line that runs ``argv`` in a new private network namespace.

    Inside, ``lo`` is up, ``224.0.0.0/4`` is routed to ``lo`` and ``MOOSE_HIL_NETNS=1`` is
    set; ``argv`` replaces the shell (``exec``), so its exit code and signals pass through.
    Needs root (see :func:`can_unshare`).
    """
    if not argv:
        raise ValueError("private_netns_command: empty argv")
    script = _SETUP_SCRIPT.format(ip=_which("ip"), env=NETNS_ENV)
    return [_which("unshare"), "-n", "--", "/bin/sh", "-c", script, "moose-hil-netns", *argv]


@functools.lru_cache(maxsize=1)
def can_unshare() -> bool:
    """True when this process may make a private network namespace (root, and it works)."""
    if os.geteuid() != 0:
        log.info("no private network namespace: not root")
        return False
    if shutil.which("unshare", path=os.environ.get("PATH", "") + ":/usr/bin:/bin") is None:
        log.info("no private network namespace: unshare missing (util-linux)")
        return False
    try:
        proc = subprocess.run(
            private_netns_command(["true"]), capture_output=True, text=True, timeout=20
        )
    except (OSError, subprocess.TimeoutExpired) as exc:
        log.info("no private network namespace: %s", exc)
        return False
    if proc.returncode != 0:
        log.info("no private network namespace: %s", proc.stderr.strip())
        return False
    return True


def udp_multicast_bus_kwargs(
    channel: str = UDP_MULTICAST_GROUP, port: int = UDP_MULTICAST_PORT
) -> dict[str, object]:
    """kwargs for ``can.Bus(**kwargs)``: a CAN FD bus over udp_multicast.

    ``hop_limit=1`` (TTL 1) keeps packets on the link even if the namespace were not
    private. Own frames come back to the sender: filter them.
    """
    return {
        "interface": "udp_multicast",
        "channel": channel,
        "port": port,
        "hop_limit": 1,
        "fd": True,
    }
