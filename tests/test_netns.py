"""udp_multicast between two processes inside a private network namespace.

Run as a script, this file is the node (``python tests/test_netns.py node NAME ID N``):
both nodes are started inside one namespace by the test.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from bus_tools.host import netns  # noqa: E402

N_FRAMES = 20


def _payload(node_id: int, i: int) -> bytes:
    return bytes((node_id + i + k) & 0xFF for k in range(64))


def _node(name: str, arb_id: int, peer_id: int, n: int) -> int:
    """One node: open the bus, say ready, wait for go, send n FD frames, collect frames."""
    import can

    netns.require_private_netns()
    bus = can.Bus(**netns.udp_multicast_bus_kwargs())
    try:
        print("ready", flush=True)
        if sys.stdin.readline().strip() != "go":
            return 2
        for i in range(n):
            bus.send(
                can.Message(
                    arbitration_id=arb_id, is_extended_id=False, is_fd=True,
                    bitrate_switch=True, data=_payload(arb_id, i),
                )
            )
        got: dict[int, list[dict]] = {arb_id: [], peer_id: []}
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and (
            len(got[arb_id]) < n or len(got[peer_id]) < n
        ):
            msg = bus.recv(timeout=0.5)
            if msg is None:
                continue
            got.setdefault(msg.arbitration_id, []).append(
                {"data": msg.data.hex(), "is_fd": msg.is_fd, "brs": msg.bitrate_switch,
                 "dlc": msg.dlc, "ext": msg.is_extended_id}
            )
        print(json.dumps({"name": name, "interfaces": netns.interfaces(),
                          "got": {str(k): v for k, v in got.items()}}), flush=True)
        return 0
    finally:
        bus.shutdown()


def _driver(n: int) -> int:
    """Inside the namespace: start two nodes, release them together, print their reports."""
    route = subprocess.run(
        [netns._which("ip"), "route", "get", netns.UDP_MULTICAST_GROUP],
        capture_output=True, text=True, check=True,
    ).stdout.strip()
    env = dict(os.environ, PYTHONPATH=str(REPO))
    nodes = [
        subprocess.Popen(
            [sys.executable, __file__, "node", name, str(a), str(b), str(n)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env,
        )
        for name, a, b in (("ecu", 0x101, 0x202), ("plant", 0x202, 0x101))
    ]
    for p in nodes:
        assert p.stdout.readline().strip() == "ready"
    for p in nodes:
        p.stdin.write("go\n")
        p.stdin.flush()
    reports = []
    for p in nodes:
        out, _ = p.communicate(timeout=30)
        assert p.returncode == 0, p.returncode
        reports.append(json.loads(out.strip().splitlines()[-1]))
    print(json.dumps({"route": route, "in_private_netns": netns.in_private_netns(),
                      "interfaces": netns.interfaces(), "nodes": reports}))
    return 0


if __name__ == "__main__":
    if sys.argv[1] == "node":
        sys.exit(_node(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])))
    sys.exit(_driver(int(sys.argv[2])))


import pytest  # noqa: E402


def test_private_netns_command_shape():
    cmd = netns.private_netns_command(["python", "-c", "print('a b')"])
    assert Path(cmd[0]).name == "unshare"
    assert cmd[1:3] == ["-n", "--"]
    script = cmd[cmd.index("-c") + 1]
    assert "link set lo up" in script
    assert "route add 224.0.0.0/4 dev lo" in script
    assert f"{netns.NETNS_ENV}=1" in script
    assert script.endswith('exec "$@"')
    assert cmd[-3:] == ["python", "-c", "print('a b')"]  # argv passed verbatim, no quoting
    with pytest.raises(ValueError):
        netns.private_netns_command([])


def test_not_private_here():
    # The test process runs on the machine's own namespace (or at least not ours).
    if os.environ.get(netns.NETNS_ENV) != "1":
        assert not netns.in_private_netns()
        with pytest.raises(netns.NetnsError, match="private network namespace"):
            netns.require_private_netns()


def test_udp_multicast_kwargs():
    kw = netns.udp_multicast_bus_kwargs()
    assert kw["interface"] == "udp_multicast"
    assert kw["fd"] is True and kw["hop_limit"] == 1
    assert kw["channel"].startswith("239.") and isinstance(kw["port"], int)


needs_unshare = pytest.mark.skipif(
    not netns.can_unshare(), reason="unshare -n not permitted here (needs root and util-linux)"
)


@needs_unshare
@pytest.mark.slow
def test_private_netns_has_only_lo_and_multicast_route():
    probe = (
        "import json, os, socket, sys; sys.path.insert(0, sys.argv[1]);"
        "from bus_tools.host import netns;"
        "print(json.dumps([netns.interfaces(), netns.in_private_netns(),"
        " os.environ.get('MOOSE_HIL_NETNS')]))"
    )
    out = subprocess.run(
        netns.private_netns_command([sys.executable, "-c", probe, str(REPO)]),
        capture_output=True, text=True, timeout=30, check=True,
    ).stdout
    assert json.loads(out) == [["lo"], True, "1"]


def test_only_lo_is_private_and_anything_else_is_refused_by_name(monkeypatch):
    monkeypatch.delenv(netns.NETNS_ENV, raising=False)
    monkeypatch.setattr(netns, "interfaces", lambda: ["lo"])
    assert netns.in_private_netns()  # no marker needed: the interfaces decide
    netns.require_private_netns()
    monkeypatch.setattr(netns, "interfaces", lambda: ["lo", "eth0", "wlan1"])
    monkeypatch.setenv(netns.NETNS_ENV, "1")  # the marker is a hint, never a condition
    assert not netns.in_private_netns()
    with pytest.raises(netns.NetnsError, match="eth0, wlan1"):
        netns.require_private_netns()
    from bus_tools.can.bus import BusUnavailableError, open_bus
    monkeypatch.delenv("MOOSE_HIL_ALLOW_HOST_MULTICAST", raising=False)
    with pytest.raises(BusUnavailableError, match=r"other than lo here \(eth0, wlan1\)"):
        open_bus(netns.udp_multicast_bus_kwargs())


USER_NETNS_PROBE = """
import json, sys
sys.path.insert(0, sys.argv[1])
from bus_tools.host import netns
from bus_tools.can.bus import open_bus
bus = open_bus(netns.udp_multicast_bus_kwargs())
bus.shutdown()
print(json.dumps([netns.interfaces(), netns.in_private_netns()]))
"""


@needs_unshare
@pytest.mark.slow
def test_a_namespace_made_by_the_user_with_unshare_is_private():
    # what a user types, without the project's marker variable: only lo, multicast routed to it
    ip = netns._which("ip")
    env = {k: v for k, v in os.environ.items() if k != netns.NETNS_ENV}
    proc = subprocess.run(
        [netns._which("unshare"), "-n", "--", "/bin/sh", "-c",
         f'{ip} link set lo up && {ip} route add 224.0.0.0/4 dev lo && exec "$@"', "sh",
         sys.executable, "-c", USER_NETNS_PROBE, str(REPO)],
        capture_output=True, text=True, timeout=30, env=env)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout) == [["lo"], True]


@needs_unshare
@pytest.mark.slow
def test_two_processes_exchange_fd_frames_over_udp_multicast():
    pytest.importorskip("msgpack", reason="python-can udp_multicast needs msgpack "
                                          "(python-can[multicast])")
    t0 = time.monotonic()
    proc = subprocess.run(
        netns.private_netns_command([sys.executable, __file__, "driver", str(N_FRAMES)]),
        capture_output=True, text=True, timeout=60,
        env=dict(os.environ, PYTHONPATH=str(REPO)),
    )
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    # Nothing can leave: the namespace has lo only and the group is routed to lo.
    assert result["interfaces"] == ["lo"] and result["in_private_netns"] is True
    assert " dev lo " in result["route"] + " ", result["route"]
    for node in result["nodes"]:
        assert node["interfaces"] == ["lo"]
        own = 0x101 if node["name"] == "ecu" else 0x202
        peer = 0x202 if own == 0x101 else 0x101
        for arb_id in (peer, own):  # the peer's frames, and our own echoed back
            frames = node["got"][str(arb_id)]
            assert [f["data"] for f in frames] == [
                _payload(arb_id, i).hex() for i in range(N_FRAMES)
            ], (node["name"], hex(arb_id))
            assert all(f["is_fd"] and f["brs"] and f["dlc"] == 64 and not f["ext"]
                       for f in frames)
        assert set(node["got"]) == {str(own), str(peer)}
    assert time.monotonic() - t0 < 30
