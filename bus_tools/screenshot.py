"""Screenshots of a saved recording, taken by a headless Rerun viewer.

``screenshot_recording("run.rrd", "scene.png", time_s=1.0)`` starts the ``rerun`` viewer of the
installed rerun-sdk with ``--headless`` (no window; rendered offscreen with Vulkan, which on a
machine without a GPU means Mesa's software rasterizer lavapipe, Debian package
``mesa-vulkan-drivers``), opens the recording in it, puts the time cursor of ``sim_time`` at
``time_s`` and saves what the viewer paints (the whole viewer, or one view) as a PNG. It drives
the viewer through rerun's experimental ``rerun.experimental.ViewerClient`` (0.41: ``open``,
``get_state``, ``set_time``, ``take_screenshot``).

Nothing leaves the machine: the viewer listens on 127.0.0.1 only (``--bind``), on a free port,
with rerun's analytics off (``recording.disable_analytics``: ``analytics_enabled: false`` in the
rerun config, ``RERUN_ANALYTICS=0``); when root, the viewer and its client run inside a private
network namespace (``netns.private_netns_command``: ``lo`` only), so it could not reach any
network even if it tried.

Also a command: ``python -m bus_tools.screenshot RUN.rrd OUT.png [--time-s 1.0] ...``.
"""

from __future__ import annotations

import argparse
import glob
import logging
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Sequence

from .errors import MooseHilError

log = logging.getLogger(__name__)

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
VULKAN_HINT = "apt-get install mesa-vulkan-drivers (Mesa's software Vulkan, lavapipe)"
_ICD_DIRS = ("/usr/share/vulkan/icd.d", "/etc/vulkan/icd.d", "/usr/local/share/vulkan/icd.d")


class ScreenshotError(MooseHilError, RuntimeError):
    """The viewer could not be started, could not load the recording, or saved no image."""


def vulkan_drivers() -> list[str]:
    """The Vulkan driver manifests (ICD files) the Vulkan loader would find here.

    ``VK_DRIVER_FILES`` / ``VK_ICD_FILENAMES`` when set, else the standard folders (and the
    ``vulkan/icd.d`` folders of ``XDG_DATA_DIRS``).
    """
    override = os.environ.get("VK_DRIVER_FILES") or os.environ.get("VK_ICD_FILENAMES")
    if override:
        return [p for p in override.split(os.pathsep) if p and Path(p).exists()]
    dirs = list(_ICD_DIRS)
    for base in os.environ.get("XDG_DATA_DIRS", "").split(os.pathsep):
        if base:
            dirs.append(os.path.join(base, "vulkan", "icd.d"))
    found: list[str] = []
    for d in dirs:
        found.extend(sorted(glob.glob(os.path.join(d, "*.json"))))
    return sorted(set(found))


def require_vulkan() -> None:
    """Raise :class:`ScreenshotError` when no Vulkan driver is installed."""
    if not vulkan_drivers():
        raise ScreenshotError(
            "no Vulkan driver: the headless rerun viewer renders with Vulkan and found no driver "
            f"manifest in {', '.join(_ICD_DIRS)}; {VULKAN_HINT}")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _tail(path: Path, n: int = 2000) -> str:
    try:
        return path.read_text(encoding="utf-8", errors="replace")[-n:]
    except OSError:
        return ""


def _explain(log_text: str) -> str:
    low = log_text.lower()
    if "no graphics adapter" in low or "no suitable adapter" in low or "vulkan" in low and "fail" in low:
        return f"the viewer found no graphics adapter: {VULKAN_HINT}"
    return "the headless rerun viewer failed"


def _find_view(views: Sequence[Any], view: str):
    key = view.strip("/").lower()
    for v in views:
        if v.view_id == view or v.name.lower() == view.lower():
            return v
    matches = [v for v in views if v.origin.strip("/").lower() == key
               or v.name.lower().startswith(view.lower())]
    if matches:
        return matches[0]
    listed = ", ".join(f"{v.name!r} (origin {v.origin})" for v in views) or "none"
    raise ScreenshotError(f"no view {view!r} in the viewer's layout; views: {listed}")


def screenshot_recording(rrd_path: str | os.PathLike, out_png: str | os.PathLike, *,
                         time_s: float | None = None, width: int = 1600, height: int = 1000,
                         blueprint: Any = None, view: str | None = None,
                         timeline: str = "sim_time", max_size: int | None = None,
                         isolate_network: bool | None = None,
                         timeout_s: float = 60.0) -> Path:
    """Open ``rrd_path`` in a headless rerun viewer and save a screenshot to ``out_png``.

    - ``time_s``: put the time cursor of ``timeline`` (a duration timeline, seconds) there;
      ``None``: at the end of the recording (the whole run drawn);
    - ``width`` x ``height``: the viewer's size in logical points (= pixels here: the headless
      viewer paints at 1 pixel per point);
    - ``blueprint``: a layout to use instead of the recording's own: a ``rerun.blueprint``
      ``Blueprint`` (or a path to a ``.rbl`` file); it applies to the recording's application;
    - ``view``: capture only the view with this name, origin (e.g. ``/scene``) or id; ``None``:
      the whole viewer;
    - ``max_size``: scale the image down so its longest side is at most this;
    - ``isolate_network``: run the viewer inside a private network namespace (``lo`` only);
      ``None``: when this process can make one (root).

    Returns the PNG's path. Raises :class:`ScreenshotError` naming what is missing (no Vulkan
    driver, no recording, no such view, the viewer failed to start or to paint).
    """
    rrd = Path(rrd_path).resolve()
    out = Path(out_png).resolve()
    if not rrd.is_file() or rrd.stat().st_size == 0:
        raise ScreenshotError(f"no recording at {rrd}")
    require_vulkan()
    if width < 64 or height < 64:
        raise ScreenshotError(f"viewer size {width}x{height} too small")
    out.parent.mkdir(parents=True, exist_ok=True)

    from .recording import RECORDING_APP_ID, disable_analytics
    disable_analytics()

    with tempfile.TemporaryDirectory(prefix="moose-hil-shot-") as tmp:
        bp_path: Path | None = None
        if blueprint is not None:
            if isinstance(blueprint, (str, os.PathLike)):
                bp_path = Path(blueprint).resolve()
            else:
                bp_path = Path(tmp) / "layout.rbl"
                blueprint.save(RECORDING_APP_ID, str(bp_path))

        if isolate_network is None:
            from .netns import can_unshare, in_private_netns
            isolate_network = not in_private_netns() and can_unshare()
        if isolate_network:
            return _in_private_netns(rrd, out, time_s=time_s, width=width, height=height,
                                     blueprint=bp_path, view=view, timeline=timeline,
                                     max_size=max_size, timeout_s=timeout_s)
        return _screenshot_here(rrd, out, time_s=time_s, width=width, height=height,
                                blueprint=bp_path, view=view, timeline=timeline,
                                max_size=max_size, timeout_s=timeout_s, tmp=Path(tmp))


def _in_private_netns(rrd: Path, out: Path, *, time_s, width, height, blueprint, view,
                      timeline, max_size, timeout_s) -> Path:
    """Run this module's command inside a private network namespace (viewer and client)."""
    from .netns import private_netns_command
    argv = [sys.executable, "-m", "bus_tools.screenshot", str(rrd), str(out),
            "--width", str(width), "--height", str(height), "--timeline", timeline,
            "--timeout-s", str(timeout_s), "--no-isolate"]
    if time_s is not None:
        argv += ["--time-s", repr(float(time_s))]
    if blueprint is not None:
        argv += ["--blueprint", str(blueprint)]
    if view is not None:
        argv += ["--view", view]
    if max_size is not None:
        argv += ["--max-size", str(max_size)]
    env = {**os.environ, "RERUN_ANALYTICS": "0"}
    src = str(Path(__file__).resolve().parent.parent)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (src, env.get("PYTHONPATH")) if p)
    proc = subprocess.run(private_netns_command(argv), env=env, capture_output=True, text=True,
                          timeout=timeout_s * 3 + 60)
    if proc.stderr.strip():
        log.debug("screenshot (private netns): %s", proc.stderr.strip()[-2000:])
    if proc.returncode != 0:
        text = proc.stderr.strip()
        at = text.find("error: ")
        raise ScreenshotError(text[at + len("error: "):] if at >= 0 else
                              f"screenshot in a private network namespace failed "
                              f"(exit {proc.returncode}): {text[-2000:]}")
    return out


def _screenshot_here(rrd: Path, out: Path, *, time_s, width, height, blueprint, view, timeline,
                     max_size, timeout_s, tmp: Path) -> Path:
    from rerun.experimental import ViewerClient

    from .recording import rerun_executable

    port = _free_port()
    viewer_log = tmp / "viewer.log"
    cmd = [rerun_executable(), "--headless", "--window-size", f"{int(width)}x{int(height)}",
           "--bind", "127.0.0.1", "--port", str(port), "--hide-welcome-screen",
           "--memory-limit", "2GiB"]
    # RERUN_APP_ONLY: what rerun's own spawn sets (no analytics opt-in prompt and the like).
    env = {**os.environ, "RERUN_ANALYTICS": "0", "RERUN_APP_ONLY": "true"}
    log.info("starting a headless rerun viewer on 127.0.0.1:%d (%dx%d)", port, width, height)
    with open(viewer_log, "wb") as logf:
        proc = subprocess.Popen(cmd, env=env, stdin=subprocess.DEVNULL, stdout=logf,
                                stderr=subprocess.STDOUT, start_new_session=True)

    def fail(what: str) -> ScreenshotError:
        text = _tail(viewer_log)
        return ScreenshotError(f"{what}; viewer log:\n{text}" if text else what)

    try:
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        deadline = time.monotonic() + timeout_s
        while True:
            if proc.poll() is not None:
                raise fail(f"{_explain(_tail(viewer_log))} (exit {proc.returncode})")
            try:
                client = ViewerClient.connect(url)
                client.get_state()
                break
            except Exception as exc:  # not listening yet
                if time.monotonic() > deadline:
                    raise fail(f"the headless rerun viewer did not answer within {timeout_s:g} s "
                               f"({exc})") from exc
                time.sleep(0.25)

        opened = client.open(str(rrd))
        if not opened.store_ids:
            raise fail(f"the viewer opened no recording from {rrd}")
        store_id = opened.store_ids[0]
        while True:
            state = client.get_state()
            rec = next((r for r in state.recordings if r.store_id == store_id), None)
            names = {t.name: t for t in rec.timelines} if rec else {}
            if not state.loading and timeline in names and names[timeline].end is not None:
                break
            if time.monotonic() > deadline:
                have = ", ".join(names) or "none"
                raise fail(f"{rrd} did not load within {timeout_s:g} s (timeline {timeline!r} "
                           f"missing? timelines: {have})")
            time.sleep(0.25)
        if blueprint is not None:
            client.open(str(blueprint))
            time.sleep(0.5)

        tl = names[timeline]
        if time_s is not None:
            if tl.time_type == "duration":
                client.set_time(timeline, duration=float(time_s), play_state="paused",
                                recording=store_id)
            else:
                client.set_time(timeline, sequence=int(round(time_s)), play_state="paused",
                                recording=store_id)
        elif tl.time_type == "duration":
            client.set_time(timeline, duration=int(tl.end) * 1e-9, play_state="paused",
                            recording=store_id)
        else:
            client.set_time(timeline, sequence=int(tl.end), play_state="paused",
                            recording=store_id)

        view_id = None
        if view is not None:
            # the layout may take a frame or two to show up after a blueprint was opened
            while True:
                try:
                    view_id = _find_view(client.get_state().views, view).view_id
                    break
                except ScreenshotError:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.25)
        # the first paint after a seek may still be fetching chunks: paint once, then keep
        client.take_screenshot(view_id, max_size=max_size)
        time.sleep(0.5)
        png = client.take_screenshot(view_id, max_size=max_size)
        if not png.startswith(PNG_SIGNATURE):
            raise fail("the viewer returned no PNG")
        for report in (r for v in client.get_state().views for r in v.reports):
            log.warning("viewer: %s: %s", report.severity, report.summary)
        out.write_bytes(png)
        log.info("saved %s (%d bytes)", out, len(png))
        return out
    finally:
        _stop(proc)


def _stop(proc: subprocess.Popen) -> None:
    """Stop the viewer this module started (its own process group)."""
    if proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, 15)
    except ProcessLookupError:
        return
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        try:
            os.killpg(proc.pid, 9)
        except ProcessLookupError:
            pass
        proc.wait(10)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bus_tools.screenshot",
                                     description="screenshot a saved .rrd in a headless viewer")
    parser.add_argument("rrd")
    parser.add_argument("out_png")
    parser.add_argument("--time-s", type=float, default=None,
                        help="time cursor on the timeline (s); default: the end")
    parser.add_argument("--width", type=int, default=1600)
    parser.add_argument("--height", type=int, default=1000)
    parser.add_argument("--timeline", default="sim_time")
    parser.add_argument("--blueprint", default=None, help="a .rbl layout to use")
    parser.add_argument("--view", default=None, help="capture only this view (name/origin)")
    parser.add_argument("--max-size", type=int, default=None)
    parser.add_argument("--timeout-s", type=float, default=60.0)
    parser.add_argument("--no-isolate", action="store_true",
                        help="do not run the viewer in a private network namespace")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    try:
        path = screenshot_recording(args.rrd, args.out_png, time_s=args.time_s, width=args.width,
                                    height=args.height, blueprint=args.blueprint,
                                    view=args.view, timeline=args.timeline,
                                    max_size=args.max_size,
                                    isolate_network=False if args.no_isolate else None,
                                    timeout_s=args.timeout_s)
    except ScreenshotError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
