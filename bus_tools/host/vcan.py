"""Virtual SocketCAN interfaces (vcan) with CAN FD: status, up, down.

CAN FD on vcan needs the interface MTU at 72 (``CANFD_MTU``); at 16 (``CAN_MTU``, the
default) python-can's socketcan bus cannot send FD frames. ``vcan_up`` sets it.
"""

from __future__ import annotations

from bus_tools.errors import MooseHilError

import logging
import os
import shutil
import socket
import subprocess
from pathlib import Path

log = logging.getLogger(__name__)

CAN_MTU = 16
CANFD_MTU = 72
_ARPHRD_CAN = 280
_SYS_NET = Path("/sys/class/net")


class VcanError(MooseHilError, RuntimeError):
    """A vcan interface could not be made; the message says why and what to run."""


def socketcan_available() -> bool:
    """True when the kernel offers SocketCAN (an AF_CAN raw socket can be created)."""
    family = getattr(socket, "PF_CAN", None)
    if family is None:
        return False
    try:
        sock = socket.socket(family, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        log.debug("no SocketCAN: %s", exc)
        return False
    sock.close()
    return True


def _read(path: Path) -> str | None:
    try:
        return path.read_text().strip()
    except OSError:
        return None


def _link(channel: str) -> dict[str, object] | None:
    """exists/up/mtu/can of a network interface, from sysfs (None when it does not exist)."""
    base = _SYS_NET / channel
    if not base.exists():
        return None
    flags = int(_read(base / "flags") or "0", 16)
    return {
        "up": bool(flags & 0x1),  # IFF_UP
        "mtu": int(_read(base / "mtu") or "0"),
        "can": _read(base / "type") == str(_ARPHRD_CAN),
    }


def vcan_ready(channel: str = "vcan0") -> bool:
    """True when ``channel`` is a CAN interface that is up with the CAN FD MTU (72)."""
    link = _link(channel)
    return bool(link and link["can"] and link["up"] and link["mtu"] == CANFD_MTU)


def vcan_status(channel: str = "vcan0") -> str:
    """One line on ``channel``: missing / down / up, MTU and whether CAN FD works."""
    link = _link(channel)
    if link is None:
        if not socketcan_available():
            return f"{channel}: missing (this kernel has no SocketCAN)"
        return f"{channel}: missing"
    if not link["can"]:
        return f"{channel}: exists but is not a CAN interface"
    state = "up" if link["up"] else "down"
    mtu = link["mtu"]
    fd = "CAN FD" if mtu == CANFD_MTU else "classic CAN only, CAN FD needs mtu 72"
    return f"{channel}: {state}, mtu {mtu} ({fd})"


def _commands_up(channel: str) -> list[list[str]]:
    return [
        ["modprobe", "vcan"],
        ["ip", "link", "add", "dev", channel, "type", "vcan"],
        ["ip", "link", "set", "dev", channel, "mtu", str(CANFD_MTU)],
        ["ip", "link", "set", "dev", channel, "up"],
    ]


def _render(cmds: list[list[str]], sudo: bool) -> str:
    prefix = "sudo " if sudo else ""
    return "\n".join("    " + prefix + " ".join(c) for c in cmds)


def _tool(name: str) -> str:
    path = os.environ.get("PATH", "") + ":/usr/local/sbin:/usr/sbin:/sbin:/usr/bin:/bin"
    found = shutil.which(name, path=path)
    if found is None:
        raise VcanError(f"{name} not found (Debian: apt-get install iproute2 kmod)")
    return found


def _run(cmd: list[str]) -> subprocess.CompletedProcess[str]:
    log.info("running: %s", " ".join(cmd))
    return subprocess.run([_tool(cmd[0]), *cmd[1:]], capture_output=True, text=True)


def _modprobe_vcan() -> bool:
    """Try ``modprobe vcan``; failure is not fatal (vcan may be built in, or no modules)."""
    try:
        proc = _run(["modprobe", "vcan"])
    except VcanError as exc:
        log.info("modprobe vcan skipped: %s", exc)
        return False
    if proc.returncode != 0:
        log.info("modprobe vcan failed (continuing): %s", proc.stderr.strip())
        return False
    return True


def vcan_up(channel: str = "vcan0") -> list[str]:
    """Make ``channel`` a vcan interface, up, with CAN FD (MTU 72); return the commands run.

    Idempotent: an interface already up with MTU 72 gives ``[]``. Raises
    :class:`VcanError` (with the exact commands to run by hand and the reason) when not
    root or when the kernel has no SocketCAN / vcan.
    """
    all_cmds = _commands_up(channel)
    link = _link(channel)
    if link is not None and not link["can"]:
        raise VcanError(f"{channel} exists and is not a CAN interface: choose another name")
    if vcan_ready(channel):
        return []
    if link is None:
        cmds = all_cmds
    elif link["mtu"] != CANFD_MTU:
        # vcan refuses an MTU change while up
        cmds = [["ip", "link", "set", "dev", channel, "down"], *all_cmds[2:]]
    else:
        cmds = all_cmds[3:]
    if os.geteuid() != 0:
        why = "" if socketcan_available() else (
            "\n(and this kernel has no SocketCAN at all: AF_CAN sockets fail)")
        raise VcanError(
            f"making {channel} needs root; run:\n{_render(cmds, sudo=True)}{why}"
        )
    if not socketcan_available() and link is None:
        # modprobe may still load can/vcan if this kernel has them as modules
        _modprobe_vcan()
        if not socketcan_available():
            raise VcanError(
                f"this kernel has no SocketCAN (AF_CAN sockets fail, CONFIG_CAN not set or "
                f"the can modules missing), so {channel} cannot be made here. On a kernel "
                f"with CAN run:\n{_render(all_cmds, sudo=True)}\nHere, use the udp_multicast "
                f"transport inside a private network namespace (bus_tools.host.netns) or the "
                f"QEMU virtual machine (bus_tools.host.vm)."
            )
    done: list[str] = []
    for cmd in cmds:
        if cmd[0] == "modprobe":
            if _modprobe_vcan():
                done.append(" ".join(cmd))
            continue
        proc = _run(cmd)
        if proc.returncode != 0:
            raise VcanError(
                f"{' '.join(cmd)} failed: {proc.stderr.strip() or proc.returncode}"
                f" (the kernel may lack the vcan module, CONFIG_CAN_VCAN). The commands "
                f"are:\n{_render(cmds, sudo=False)}"
            )
        done.append(" ".join(cmd))
    if not vcan_ready(channel):
        raise VcanError(f"{channel} is not ready after: {'; '.join(done)}: "
                        f"{vcan_status(channel)}")
    log.info("%s", vcan_status(channel))
    return done


def vcan_down(channel: str = "vcan0") -> list[str]:
    """Delete the vcan interface ``channel``; return the commands run (``[]`` if missing)."""
    link = _link(channel)
    if link is None:
        return []
    if not link["can"]:
        raise VcanError(f"{channel} is not a CAN interface: not touching it")
    cmd = ["ip", "link", "delete", "dev", channel]
    if os.geteuid() != 0:
        raise VcanError(f"deleting {channel} needs root; run:\n    sudo {' '.join(cmd)}")
    proc = _run(cmd)
    if proc.returncode != 0:
        raise VcanError(f"{' '.join(cmd)} failed: {proc.stderr.strip() or proc.returncode}")
    return [" ".join(cmd)]
