"""Run a command on real SocketCAN (vcan0, CAN FD) inside a small QEMU virtual machine.

For kernels without SocketCAN (``CONFIG_CAN`` not set). The recipe (seen working
on this project's machines): Debian's ``linux-image-amd64`` kernel, fetched with
``apt-get download`` and unpacked with ``dpkg -x`` (never installed); an initramfs of a
static busybox plus the virtio, 9p and CAN modules; the host's root file system shared
read-only over 9p and used as the guest's root through ``chroot``, so the guest runs the
host's own programs (python, candump, the project's venv).

A second 9p share makes the host folder ``workdir`` writable in the guest, at the same path
inside the chroot (so paths are the same on both sides). The command is passed in
``workdir/.moose-vm/command.sh`` (no kernel command line quoting); the guest writes its
exit code to ``workdir/.moose-vm/exitcode``.

The guest runs under TCG (KVM hung at boot on the machine this was written on): it boots in
seconds but runs Python roughly 25 times slower than the host.
"""

from __future__ import annotations

from bus_tools.errors import MooseHilError

import contextlib
import dataclasses
import fcntl
import gzip
import hashlib
import json
import logging
import lzma
import os
import platform
import re
import shutil
import struct
import subprocess
import tempfile
import threading
import time
from pathlib import Path

log = logging.getLogger(__name__)

#: Modules for the guest, in insertion order (dependencies found on the way go first).
MODULES = (
    "virtio_ring", "virtio", "virtio_pci_legacy_dev", "virtio_pci_modern_dev", "virtio_pci",
    "netfs", "fscache", "9pnet", "9pnet_virtio", "9p", "can", "can-raw", "can-dev", "vcan",
)
KERNEL_META_PACKAGE = "linux-image-amd64"
QEMU = "qemu-system-x86_64"
DEFAULT_CACHE_DIR = Path.home() / ".cache" / "moose-hil" / "vm"
GUEST_PATH = "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"
#: Lines the guest's init prints; the host timestamps them.
MARK_INIT = "moose-vm: init"
MARK_READY = "moose-vm: ready"
MARK_EXIT = "moose-vm: exit"
_CTL = ".moose-vm"  # control folder inside workdir
_ANSI = re.compile(r"\x1b(\[[0-9;?]*[A-Za-z]|c)")

_INIT = r"""#!/bin/busybox sh
/bin/busybox --install -s /bin
export PATH=/bin
mount -t proc proc /proc
mount -t sysfs sys /sys
mount -t devtmpfs dev /dev
echo "@MARK_INIT@"
fail() { echo "moose-vm: FAILED: $*"; poweroff -f; }
for m in $(cat /modules.order); do
    insmod "/lib/modules/$m" || echo "moose-vm: insmod $m failed"
done
mkdir -p /newroot /work-out
o=trans=virtio,version=9p2000.L,msize=262144
mount -t 9p -o "$o,ro,cache=loose" hostroot /newroot || fail "mount hostroot"
mount -t 9p -o "$o" workdir /work-out || fail "mount workdir"
wd="$(cat /work-out/@CTL@/guest-path)"
mount -t proc proc /newroot/proc || fail "mount proc"
mount -t sysfs sys /newroot/sys || fail "mount sys"
mount -t devtmpfs dev /newroot/dev || fail "mount dev"
# the host's /tmp stays visible (read-only, like the rest): a checkout or a test's folder may
# live there (CI clones into one). The guest's writable scratch space is a tmpfs under /run.
mount -t tmpfs -o mode=1777 run /newroot/run || fail "mount run"
mkdir -p /newroot/run/moose-tmp && chmod 1777 /newroot/run/moose-tmp
mkdir -p "/newroot$wd" && mount -o bind /work-out "/newroot$wd" || fail "bind $wd"
ip link add dev vcan0 type vcan || chroot /newroot ip link add dev vcan0 type vcan
ip link set dev vcan0 mtu 72 || chroot /newroot ip link set dev vcan0 mtu 72
ip link set dev vcan0 up || chroot /newroot ip link set dev vcan0 up
ip link set dev lo up
echo "@MARK_READY@ $(cat /sys/class/net/vcan0/mtu 2>/dev/null)"
chroot /newroot /usr/bin/env -i PATH="@GUEST_PATH@" HOME=/run/moose-tmp \
    TMPDIR=/run/moose-tmp TERM=dumb \
    LANG=C.UTF-8 PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 MOOSE_HIL_VM=1 \
    /bin/sh -c 'cd "$1" && exec /bin/sh "$1/@CTL@/command.sh"' sh "$wd"
rc=$?
echo "$rc" > /work-out/@CTL@/exitcode
sync
echo "@MARK_EXIT@ $rc"
umount "/newroot$wd" /work-out 2>/dev/null
poweroff -f
"""


CANDUMP_READY = r"""i=0
while ! grep -qE '^ +vcan0 .* raw *$' /proc/net/can/rcvlist_all 2>/dev/null; do
    i=$((i + 1)); [ $i -gt 200 ] && { echo "candump did not start"; exit 90; }
    sleep 0.05
done"""
"""Shell lines for a guest command: wait until a ``candump vcan0`` started in the background has
bound its raw socket, so that it sees every frame sent after this."""


class VmError(MooseHilError, RuntimeError):
    """The virtual machine cannot be built or run; the message says why."""


@dataclasses.dataclass(frozen=True)
class VmAssets:
    kernel: Path  # vmlinuz
    initramfs: Path  # cpio.gz
    kernel_release: str  # e.g. 6.1.0-58-amd64
    modules: tuple[str, ...]  # .ko file names in insertion order


@dataclasses.dataclass(frozen=True)
class VmResult:
    returncode: int | None  # exit code of the command; None if the guest never reported one
    console: str  # the serial console (kernel, init and the command's stdout/stderr)
    boot_s: float | None = None  # QEMU start until the command starts (init done)
    total_s: float = 0.0  # QEMU start until QEMU exits
    timed_out: bool = False


def _init_script() -> str:
    s = _INIT
    for key, val in (("@MARK_INIT@", MARK_INIT), ("@MARK_READY@", MARK_READY),
                     ("@MARK_EXIT@", MARK_EXIT), ("@CTL@", _CTL), ("@GUEST_PATH@", GUEST_PATH)):
        s = s.replace(key, val)
    return s


# ---------------------------------------------------------------- availability

def _elf_is_static(path: Path) -> bool:
    """True for an ELF64 executable without a program interpreter (statically linked)."""
    try:
        with open(path, "rb") as f:
            head = f.read(64)
            if head[:4] != b"\x7fELF" or head[4] != 2:
                return False
            phoff, = struct.unpack_from("<Q", head, 0x20)
            phentsize, phnum = struct.unpack_from("<HH", head, 0x36)
            f.seek(phoff)
            table = f.read(phentsize * phnum)
    except OSError:
        return False
    return all(struct.unpack_from("<I", table, i * phentsize)[0] != 3 for i in range(phnum))


def _static_busybox() -> Path | None:
    for cand in ("/bin/busybox", "/usr/bin/busybox"):
        if _elf_is_static(Path(cand)):
            return Path(cand)
    return None


def _cached(cache_dir: Path) -> dict | None:
    try:
        info = json.loads((cache_dir / "assets.json").read_text())
    except (OSError, ValueError):
        return None
    if all(Path(info.get(k, "/nonexistent")).is_file() for k in ("kernel", "initramfs")):
        return info
    return None


def vm_available(cache_dir: Path | None = None) -> tuple[bool, str]:
    """Whether :func:`run_in_vm` can work here, and why not (``(False, reason)``)."""
    cache_dir = Path(cache_dir or DEFAULT_CACHE_DIR)
    if platform.system() != "Linux" or platform.machine() not in ("x86_64", "AMD64"):
        return False, f"the VM needs an x86_64 Linux host, not {platform.machine()}"
    if shutil.which(QEMU) is None:
        return False, f"{QEMU} missing (Debian: apt-get install qemu-system-x86)"
    if _cached(cache_dir) is None:
        missing = [t for t in ("apt-get", "dpkg-deb", "dpkg") if shutil.which(t) is None]
        if missing:
            return False, f"no cached VM assets in {cache_dir} and {', '.join(missing)} missing"
    return True, ""


# ---------------------------------------------------------------- building

def _run(cmd: list[str], cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    log.info("running: %s", " ".join(cmd))
    proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True)
    if proc.returncode != 0:
        log.debug("stderr: %s", proc.stderr)
    return proc


def _apt_download(spec: str, dest: Path) -> Path:
    """``apt-get download spec`` into dest (``apt-get update`` once if root and needed)."""
    cmd = ["apt-get", "download", spec]
    if os.geteuid() == 0:
        cmd[1:1] = ["-o", "APT::Sandbox::User=root"]
    before = set(dest.glob("*.deb"))
    proc = _run(cmd, cwd=dest)
    if proc.returncode != 0 and os.geteuid() == 0:
        _run(["apt-get", "update", "-qq"])
        proc = _run(cmd, cwd=dest)
    if proc.returncode != 0:
        raise VmError(f"apt-get download {spec} failed: {proc.stderr.strip()}")
    new = sorted(set(dest.glob("*.deb")) - before)
    if not new:
        name = spec.split("=")[0]
        new = sorted(dest.glob(f"{name}_*.deb"))
    if not new:
        raise VmError(f"apt-get download {spec} gave no .deb")
    return new[-1]


def _deb_depends(deb: Path) -> list[str]:
    proc = _run(["dpkg-deb", "-f", str(deb), "Depends"])
    if proc.returncode != 0:
        raise VmError(f"dpkg-deb -f {deb} failed: {proc.stderr.strip()}")
    return [d.strip() for d in proc.stdout.replace("|", ",").split(",") if d.strip()]


def _norm(name: str) -> str:
    for suffix in (".ko.xz", ".ko.zst", ".ko.gz", ".ko"):
        if name.endswith(suffix):
            name = name[: -len(suffix)]
            break
    return name.replace("-", "_")


def _ko_bytes(path: Path) -> bytes:
    """A module's plain ELF bytes (decompressing .ko.xz / .ko.gz / .ko.zst on the host)."""
    raw = path.read_bytes()
    if path.name.endswith(".xz"):
        return lzma.decompress(raw)
    if path.name.endswith(".gz"):
        return gzip.decompress(raw)
    if path.name.endswith(".zst"):
        if shutil.which("zstd") is None:
            raise VmError(f"{path.name} is zstd-compressed and zstd is missing (apt-get install zstd)")
        return subprocess.run(["zstd", "-dc", str(path)], capture_output=True, check=True).stdout
    return raw


def _modinfo_depends(elf: bytes) -> list[str]:
    """The ``depends=`` field of a module's ``.modinfo`` ELF section."""
    shoff, = struct.unpack_from("<Q", elf, 0x28)
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", elf, 0x3A)

    def section(i: int) -> tuple[int, int, int]:
        base = shoff + i * shentsize
        name, = struct.unpack_from("<I", elf, base)
        offset, size = struct.unpack_from("<QQ", elf, base + 0x18)
        return name, offset, size

    _, str_off, _ = section(shstrndx)
    for i in range(shnum):
        name, offset, size = section(i)
        end = elf.index(b"\0", str_off + name)
        if elf[str_off + name:end] == b".modinfo":
            for field in elf[offset:offset + size].split(b"\0"):
                if field.startswith(b"depends="):
                    return [d for d in field[8:].decode().split(",") if d]
            return []
    return []


def _resolve_modules(moddir: Path, wanted: tuple[str, ...]) -> list[tuple[str, bytes]]:
    """(file name, plain bytes) of the wanted modules and their dependencies, deps first."""
    files = {_norm(p.name): p for p in (moddir / "kernel").rglob("*.ko*")}
    builtin: set[str] = set()
    if (moddir / "modules.builtin").is_file():
        builtin = {_norm(Path(line).name) for line in (moddir / "modules.builtin").read_text().split()}
    dep_file: dict[str, list[str]] = {}
    if (moddir / "modules.dep").is_file():
        for line in (moddir / "modules.dep").read_text().splitlines():
            mod, _, deps = line.partition(":")
            dep_file[_norm(Path(mod).name)] = [_norm(Path(d).name) for d in deps.split()]
    out: list[tuple[str, bytes]] = []
    seen: set[str] = set()

    def visit(name: str, chain: tuple[str, ...]) -> None:
        key = _norm(name)
        if key in seen:
            return
        seen.add(key)
        if key not in files:
            if key in builtin:
                log.info("module %s is built into the kernel", name)
                return
            raise VmError(f"kernel module {name} not found under {moddir} (needed by {chain})")
        data = _ko_bytes(files[key])
        deps = dep_file.get(key) if dep_file else None
        for dep in deps if deps is not None else _modinfo_depends(data):
            visit(dep, (*chain, name))
        out.append((f"{key}.ko", data))

    for name in wanted:
        visit(name, ())
    return out


def _fetch_kernel(cache_dir: Path) -> dict:
    """Download and unpack the Debian kernel; keep vmlinuz and the needed modules only."""
    for tool in ("apt-get", "dpkg-deb", "dpkg"):
        if shutil.which(tool) is None:
            raise VmError(f"{tool} missing: cannot fetch the {KERNEL_META_PACKAGE} kernel")
    with tempfile.TemporaryDirectory(dir=cache_dir, prefix="fetch-") as tmp:
        tmp = Path(tmp)
        meta = _apt_download(KERNEL_META_PACKAGE, tmp)
        image = next((d for d in _deb_depends(meta) if d.startswith("linux-image-")), None)
        if image is None:
            raise VmError(f"{meta.name} depends on no linux-image-* package")
        name, _, version = image.partition(" ")
        version = version.strip("()= ")
        deb = _apt_download(f"{name}={version}" if version else name, tmp)
        root = tmp / "root"
        proc = _run(["dpkg", "-x", str(deb), str(root)])
        if proc.returncode != 0:
            raise VmError(f"dpkg -x {deb.name} failed: {proc.stderr.strip()}")
        vmlinuz = sorted((root / "boot").glob("vmlinuz-*"))
        moddirs = sorted(p for p in (root / "lib" / "modules").glob("*") if p.is_dir())
        if not vmlinuz or not moddirs:
            raise VmError(f"{deb.name} has no vmlinuz or no lib/modules")
        release = moddirs[-1].name
        dest = cache_dir / "kernel" / release
        if dest.exists():
            shutil.rmtree(dest)
        (dest / "modules").mkdir(parents=True)
        modules = _resolve_modules(moddirs[-1], MODULES)
        for fname, data in modules:
            (dest / "modules" / fname).write_bytes(data)
        shutil.copy2(vmlinuz[-1], dest / "vmlinuz")
        info = {"package": name, "version": version, "release": release,
                "kernel": str(dest / "vmlinuz"), "modules": [m for m, _ in modules]}
        (dest / "kernel.json").write_text(json.dumps(info, indent=1))
    log.info("fetched kernel %s (%s %s)", release, name, version)
    return info


def _get_busybox(cache_dir: Path) -> Path:
    cached = cache_dir / "busybox"
    if cached.is_file():
        return cached
    src = _static_busybox()
    if src is None:
        with tempfile.TemporaryDirectory(dir=cache_dir, prefix="fetch-") as tmp:
            deb = _apt_download("busybox-static", Path(tmp))
            proc = _run(["dpkg", "-x", str(deb), str(Path(tmp) / "root")])
            src = Path(tmp) / "root" / "bin" / "busybox"
            if proc.returncode != 0 or not _elf_is_static(src):
                raise VmError("could not get a static busybox (apt-get install busybox-static)")
            shutil.copy2(src, cached.with_suffix(".tmp"))
    else:
        shutil.copy2(src, cached.with_suffix(".tmp"))
    cached.with_suffix(".tmp").replace(cached)
    return cached


def _newc(entries: list[tuple[str, int, bytes, tuple[int, int]]]) -> bytes:
    """A cpio archive (newc) of (name, mode, data, (rdevmajor, rdevminor)) entries."""
    out = bytearray()

    def pad() -> None:
        out.extend(b"\0" * (-len(out) % 4))

    for ino, (name, mode, data, (major, minor)) in enumerate(
            [*entries, ("TRAILER!!!", 0, b"", (0, 0))], start=1):
        raw = name.encode() + b"\0"
        fields = (ino, mode, 0, 0, 1, 0, len(data), 0, 0, major, minor, len(raw), 0)
        out.extend(b"070701" + b"".join(b"%08X" % f for f in fields) + raw)
        pad()
        out.extend(data)
        pad()
    return bytes(out)


def _build_initramfs(kernel_dir: Path, busybox: Path, modules: list[str], dest: Path) -> None:
    d, f, c = 0o040755, 0o100644, 0o020600
    entries: list[tuple[str, int, bytes, tuple[int, int]]] = [
        (name, d, b"", (0, 0))
        for name in ("bin", "dev", "proc", "sys", "tmp", "newroot", "work-out", "lib",
                     "lib/modules", "etc")
    ]
    entries += [
        ("dev/console", c, b"", (5, 1)),
        ("dev/null", 0o020666, b"", (1, 3)),
        ("init", 0o100755, _init_script().encode(), (0, 0)),
        ("bin/busybox", 0o100755, busybox.read_bytes(), (0, 0)),
        ("modules.order", f, ("\n".join(modules) + "\n").encode(), (0, 0)),
    ]
    entries += [(f"lib/modules/{m}", f, (kernel_dir / "modules" / m).read_bytes(), (0, 0))
                for m in modules]
    tmp = dest.with_suffix(".tmp")
    tmp.write_bytes(gzip.compress(_newc(entries), compresslevel=6, mtime=0))
    tmp.replace(dest)


@contextlib.contextmanager
def _locked(cache_dir: Path):
    cache_dir.mkdir(parents=True, exist_ok=True)
    with open(cache_dir / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def build_vm_assets(cache_dir: Path | None = None) -> VmAssets:
    """Kernel and initramfs for :func:`run_in_vm`, built once and cached under cache_dir.

    The first call downloads the kernel (``apt-get download``, ~70 MB), keeps vmlinuz and
    the modules it needs and builds the initramfs; later calls reuse them without touching
    apt. Safe to call from several processes at once (a lock file serialises them).
    """
    cache_dir = Path(cache_dir or DEFAULT_CACHE_DIR).expanduser().resolve()
    with _locked(cache_dir):
        kernels = sorted((cache_dir / "kernel").glob("*/kernel.json"))
        info = None
        for k in reversed(kernels):
            with contextlib.suppress(OSError, ValueError):
                cand = json.loads(k.read_text())
                if Path(cand["kernel"]).is_file() and all(
                        (k.parent / "modules" / m).is_file() for m in cand["modules"]):
                    info = cand
                    break
        if info is None:
            info = _fetch_kernel(cache_dir)
        kernel_dir = Path(info["kernel"]).parent
        busybox = _get_busybox(cache_dir)
        stamp = hashlib.sha256()
        stamp.update(_init_script().encode())
        stamp.update(json.dumps(info["modules"]).encode())
        stamp.update(busybox.read_bytes())
        initramfs = kernel_dir / f"initramfs-{stamp.hexdigest()[:16]}.cpio.gz"
        if not initramfs.is_file():
            for old in kernel_dir.glob("initramfs-*.cpio.gz"):
                old.unlink()
            _build_initramfs(kernel_dir, busybox, info["modules"], initramfs)
            log.info("built %s", initramfs)
        assets = VmAssets(kernel=Path(info["kernel"]), initramfs=initramfs,
                          kernel_release=info["release"], modules=tuple(info["modules"]))
        (cache_dir / "assets.json").write_text(json.dumps(
            {"kernel": str(assets.kernel), "initramfs": str(initramfs),
             "release": assets.kernel_release}, indent=1))
    return assets


# ---------------------------------------------------------------- running

def _qemu_path(path: Path) -> str:
    return str(path).replace(",", ",,")


def qemu_command(assets: VmAssets, workdir: Path, *, memory_mb: int = 2048,
                 smp: int = 2) -> list[str]:
    """The QEMU command line used by :func:`run_in_vm` (for logs and debugging)."""
    return [
        QEMU, "-accel", "tcg", "-cpu", "max", "-m", str(memory_mb), "-smp", str(smp),
        "-nographic", "-no-reboot", "-nic", "none",
        "-kernel", str(assets.kernel), "-initrd", str(assets.initramfs),
        "-append", "console=ttyS0 quiet loglevel=3 panic=-1",
        "-fsdev", "local,id=r,path=/,security_model=passthrough,readonly=on,multidevs=remap",
        "-device", "virtio-9p-pci,fsdev=r,mount_tag=hostroot",
        "-fsdev", f"local,id=w,path={_qemu_path(workdir)},security_model=passthrough,"
                  "multidevs=remap",
        "-device", "virtio-9p-pci,fsdev=w,mount_tag=workdir",
    ]


def run_in_vm(command: str, *, timeout_s: float = 300, workdir: Path,
              assets: VmAssets | None = None, cache_dir: Path | None = None,
              memory_mb: int = 2048, smp: int = 2) -> VmResult:
    """Boot the VM, run ``command`` with ``sh`` in ``workdir`` (on real vcan0), power off.

    Inside: root is the host's root (read-only, 9p), ``workdir`` is writable at its host
    path and is the current directory, ``TMPDIR`` and ``HOME`` are a tmpfs
    (/run/moose-tmp; the host's /tmp stays visible read-only), vcan0 is up with MTU 72
    (CAN FD), ``PYTHONDONTWRITEBYTECODE=1``, ``MOOSE_HIL_VM=1``. The command's output
    goes to the console, returned in :attr:`VmResult.console`. A guest still running after
    ``timeout_s`` is killed (``timed_out=True``, ``returncode=None``).
    """
    workdir = Path(workdir).resolve()
    if not workdir.is_dir():
        raise VmError(f"workdir {workdir} is not a folder")
    if "\n" in str(workdir):
        raise VmError("workdir path must not contain a newline")
    if assets is None:
        assets = build_vm_assets(cache_dir)
    ctl = workdir / _CTL
    ctl.mkdir(exist_ok=True)
    (ctl / "exitcode").unlink(missing_ok=True)
    (ctl / "guest-path").write_text(str(workdir))
    (ctl / "command.sh").write_text(command if command.endswith("\n") else command + "\n")
    cmd = qemu_command(assets, workdir, memory_mb=memory_mb, smp=smp)
    log.info("booting: %s", " ".join(cmd))

    lines: list[str] = []
    marks: dict[str, float] = {}
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT)

    def reader() -> None:
        assert proc.stdout is not None
        for raw in proc.stdout:
            line = _ANSI.sub("", raw.decode("utf-8", "replace")).replace("\r", "").rstrip("\n")
            lines.append(line)
            for mark in (MARK_INIT, MARK_READY, MARK_EXIT):
                if line.startswith(mark) and mark not in marks:
                    marks[mark] = time.monotonic() - t0
            log.debug("vm: %s", line)

    thread = threading.Thread(target=reader, daemon=True)
    thread.start()
    timed_out = False
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        timed_out = True
        log.warning("VM still running after %.0f s: killing it", timeout_s)
        proc.kill()
        proc.wait()
    finally:
        thread.join(timeout=5)
    total = time.monotonic() - t0
    rc: int | None = None
    with contextlib.suppress(OSError, ValueError):
        rc = int((ctl / "exitcode").read_text().strip())
    console = "\n".join(lines)
    if rc is None and not timed_out:
        log.warning("the VM exited (qemu %s) without the command's exit code", proc.returncode)
    log.info("VM: boot %.1f s, total %.1f s, exit %s",
             marks.get(MARK_READY, float("nan")), total, rc)
    return VmResult(returncode=rc, console=console, boot_s=marks.get(MARK_READY),
                    total_s=total, timed_out=timed_out)
