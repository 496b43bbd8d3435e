"""Real SocketCAN end to end: candump, cansend and python-can's socketcan bus on vcan0 (CAN FD).

Where the host has no usable vcan0 (this kernel has no SocketCAN), the check runs inside the
QEMU virtual machine of ``bus_tools.host.vm``; where vcan0 is up with MTU 72, on the host itself.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from bus_tools.host import vcan, vm

REPO = Path(__file__).resolve().parents[1]

PY_FRAMES = [  # sent by python-can; (id, extended, brs, data)
    (0x456, False, True, bytes(range(12))),
    (0x1ABCDE01, True, False, bytes(range(64))),
]

PROBE = """
import json, sys
sys.path.insert(0, {repo!r})
import can
from bus_tools.host import vcan
info = {{"socketcan": vcan.socketcan_available(), "status": vcan.vcan_status("vcan0")}}
with can.Bus(interface="socketcan", channel="vcan0", fd=True) as bus:
    for arb_id, ext, brs, data in {frames!r}:
        bus.send(can.Message(arbitration_id=arb_id, is_extended_id=ext, is_fd=True,
                             bitrate_switch=brs, data=data))
if {in_vm!r}:  # exercise vcan_up/vcan_down on a second interface (root, SocketCAN there)
    info["up"] = vcan.vcan_up("vcan1")
    info["status1"] = vcan.vcan_status("vcan1")
    info["up_again"] = vcan.vcan_up("vcan1")
    info["down"] = vcan.vcan_down("vcan1")
    info["status1_after"] = vcan.vcan_status("vcan1")
json.dump(info, open("probe.json", "w"))
"""

SCRIPT = """
set -u
candump -L vcan0 > out.log 2> candump.err &
dump=$!
# wait until candump's raw socket is bound on vcan0
@CANDUMP_READY@
cansend vcan0 123##1112233 || exit 91
@PYTHON@ probe.py || exit 92
sleep 0.3
kill -INT $dump
wait $dump
exit 0
"""


def _host_has_vcan0() -> bool:
    return vcan.socketcan_available() and vcan.vcan_ready("vcan0") and bool(
        shutil.which("candump"))


@pytest.mark.slow
def test_vcan0_candump_cansend_python_can_fd(tmp_path, record_property, capsys):
    on_host = _host_has_vcan0()
    if not on_host:
        ok, why = vm.vm_available()
        if not ok:
            pytest.skip(f"no vcan0 and no qemu-system-x86_64 ({why})")
    for tool in ("candump", "cansend"):
        if shutil.which(tool) is None:
            pytest.skip(f"{tool} missing (Debian: apt-get install can-utils)")
    (tmp_path / "probe.py").write_text(
        PROBE.format(repo=str(REPO), frames=PY_FRAMES, in_vm=not on_host))
    script = SCRIPT.replace("@CANDUMP_READY@", vm.CANDUMP_READY).replace("@PYTHON@", sys.executable)

    t0 = time.monotonic()
    if on_host:
        proc = subprocess.run(["sh", "-c", script], cwd=tmp_path, capture_output=True,
                              text=True, timeout=60)
        rc, console, boot = proc.returncode, proc.stdout + proc.stderr, 0.0
    else:
        vm.build_vm_assets()  # first run on a machine: downloads the kernel (not timed)
        t0 = time.monotonic()
        result = vm.run_in_vm(script, workdir=tmp_path, timeout_s=240)
        assert not result.timed_out, result.console[-3000:]
        rc, console, boot = result.returncode, result.console, result.boot_s
    total = time.monotonic() - t0
    record_property("boot_s", boot)
    record_property("total_s", total)
    with capsys.disabled():
        print(f"\n[vcan0 {'host' if on_host else 'vm'}: boot {boot:.1f} s, total {total:.1f} s] ",
              end="")
    assert rc == 0, console[-3000:]

    probe = json.loads((tmp_path / "probe.json").read_text())
    assert probe["socketcan"] is True
    assert probe["status"] == "vcan0: up, mtu 72 (CAN FD)"
    if not on_host:
        assert probe["up"][-1] == "ip link set dev vcan1 up", probe
        assert probe["status1"] == "vcan1: up, mtu 72 (CAN FD)"
        assert probe["up_again"] == []
        assert probe["down"] == ["ip link delete dev vcan1"]
        assert probe["status1_after"] == "vcan1: missing"

    lines = (tmp_path / "out.log").read_text().splitlines()
    assert len(lines) == 3, lines
    # candump -L: "(seconds.micros) vcan0 ID##<flags><hex>"; the flags nibble shows
    # CANFD_FDF (4) besides BRS (1) on current can-utils, so "##1" is logged as "##5".
    for line in lines:
        ts, chan, frame = line.split()
        assert ts.startswith("(") and ts.endswith(")") and chan == "vcan0", line
    assert lines[0].split()[2] in ("123##1112233", "123##5112233")
    assert lines[1].split()[2] in ("456##1" + PY_FRAMES[0][3].hex().upper(),
                                   "456##5" + PY_FRAMES[0][3].hex().upper())
    assert lines[2].split()[2] in ("1ABCDE01##0" + PY_FRAMES[1][3].hex().upper(),
                                   "1ABCDE01##4" + PY_FRAMES[1][3].hex().upper())

    msgs = list(can.io.CanutilsLogReader(tmp_path / "out.log"))
    assert [(m.arbitration_id, m.is_extended_id, m.is_fd, m.bitrate_switch, bytes(m.data))
            for m in msgs] == [
        (0x123, False, True, True, bytes.fromhex("112233")),
        *[(i, ext, True, brs, data) for i, ext, brs, data in PY_FRAMES],
    ]
    assert all(m.channel == "vcan0" for m in msgs)
    assert total < 120, f"took {total:.0f} s"
