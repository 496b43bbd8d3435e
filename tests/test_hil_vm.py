"""ECU and plant on real SocketCAN vcan0 (in a QEMU VM where this kernel has no CAN): a short
lockstep run captured by can-utils' candump, every frame decoded with cantools."""

from __future__ import annotations

import json
import shutil
import sys
import time
from collections import Counter
from pathlib import Path

import cantools
import pytest

from bus_tools.host import vcan, vm

REPO = Path(__file__).resolve().parents[1]

SCRIPT = """
set -u
export RERUN_ANALYTICS=0 PYTHONDONTWRITEBYTECODE=1 MOOSE_HIL_CACHE=@CACHE@
candump -L vcan0 > capture.log 2> candump.err &
dump=$!
@CANDUMP_READY@
@MOOSE@ run --scenario straight --mode lockstep --until-s 2.5 --summary summary.json > run.out 2>&1
rc=$?
# a channel that does not exist, and one that is down: clear errors, exit 1
@MOOSE@ ecu --interface socketcan --channel vcan9 --wait-for-plant-s 1 > vcan9.out 2>&1
echo "$?" > vcan9.rc
ip link add dev vcan8 type vcan && ip link set dev vcan8 mtu 72
@MOOSE@ ecu --interface socketcan --channel vcan8 --wait-for-plant-s 1 > vcan8.out 2>&1
echo "$?" > vcan8.rc
sleep 0.5
kill -INT $dump
wait $dump
exit $rc
"""


@pytest.mark.slow
def test_ecu_and_plant_on_real_vcan0_decode_with_cantools(tmp_path, capsys):
    on_host = vcan.socketcan_available() and vcan.vcan_ready("vcan0") and shutil.which("candump")
    if not on_host:
        ok, why = vm.vm_available()
        if not ok:
            pytest.skip(f"no vcan0 and no qemu-system-x86_64 ({why})")
    if shutil.which("candump") is None:
        pytest.skip("candump missing (Debian: apt-get install can-utils)")
    moose = str(Path(sys.executable).with_name("moose-hil"))
    # the plant's compiled tick functions, built here: compiling under TCG would take minutes
    from plant.model import PlantModel
    PlantModel().prepare()
    import os
    cache = os.environ.get("MOOSE_HIL_CACHE", str(Path.home() / ".cache" / "moose-hil"))
    script = (SCRIPT.replace("@CANDUMP_READY@", vm.CANDUMP_READY).replace("@MOOSE@", moose)
              .replace("@CACHE@", cache))
    t0 = time.monotonic()
    if on_host:
        import subprocess
        proc = subprocess.run(["sh", "-c", script], cwd=tmp_path, capture_output=True, text=True,
                              timeout=300)
        rc, console = proc.returncode, proc.stdout + proc.stderr
    else:
        vm.build_vm_assets()
        result = vm.run_in_vm(script, workdir=tmp_path, timeout_s=500)
        assert not result.timed_out, result.console[-3000:]
        rc, console = result.returncode, result.console
    with capsys.disabled():
        print(f"\n[HIL on vcan0 ({'host' if on_host else 'vm'}): {time.monotonic() - t0:.0f} s] ",
              end="")
    run_out = (tmp_path / "run.out").read_text() if (tmp_path / "run.out").exists() else ""
    assert rc == 0, run_out[-3000:] + console[-2000:]

    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["interface"] == "socketcan" and summary["channel"] == "vcan0"
    assert summary["mode"] == "lockstep"
    assert summary["sim_time_s"] > 0.05

    db = cantools.database.load_file(REPO / "dbc" / "moose_hil.dbc")
    senders = {m.frame_id: m.senders[0] for m in db.messages}
    names = Counter()
    by_sender = Counter()
    lines = (tmp_path / "capture.log").read_text().splitlines()
    assert len(lines) >= 2 * summary["ticks"] > 100
    for line in lines:
        _, channel, frame = line.split()[:3]
        assert channel == "vcan0"
        can_id, data = frame.split("##")
        frame_id = int(can_id, 16)
        message = db.get_message_by_frame_id(frame_id)
        message.decode(bytes.fromhex(data[1:]))  # every captured frame decodes
        names[message.name] += 1
        by_sender[senders[frame_id]] += 1
    # candump saw every frame the plant sent, and one command per state frame (lockstep)
    assert by_sender["PLANT"] == summary["bus"]["frames_sent"]
    assert names["PLANT_STATE"] == summary["ticks"]
    assert names["ECU_COMMAND"] == names["PLANT_STATE"], (names, summary["bus"])
    assert names["ECU_PLAN_DIAG"] >= 1

    # bad channels on real SocketCAN: named, with what was expected, no traceback
    for channel, needle in (("vcan9", "does not exist"), ("vcan8", "down")):
        out = (tmp_path / f"{channel}.out").read_text()
        assert (tmp_path / f"{channel}.rc").read_text().strip() == "1", out
        assert f"error: CAN channel '{channel}'" in out and needle in out, out
        assert "Traceback" not in out
