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

Also a command: ``python -m bus_tools.record.screenshot RUN.rrd OUT.png [--time-s 1.0] ...``.
"""

from __future__ import annotations

import argparse
import glob
import logging
import os
import re
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any, Sequence

from bus_tools.errors import MooseHilError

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


_ANSI = re.compile(r"\x1b\[[0-9;]*m")


def _tail(path: Path, n: int = 1500) -> str:
    try:
        text = _ANSI.sub("", path.read_text(encoding="utf-8", errors="replace"))
    except OSError:
        return ""
    text = "\n".join(line for line in text.splitlines() if not line.startswith("  "))
    return text[-n:]


def _explain(log_text: str) -> str:
    low = log_text.lower()
    if any(m in low for m in ("no graphics adapter", "no suitable adapter",
                              "failed to get render context", "failed to create wgpu")):
        return f"the headless viewer found no usable graphics adapter (Vulkan): {VULKAN_HINT}"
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
                         view: str | None = None, solo: bool = False,
                         visual_bounds: tuple[Sequence[float], Sequence[float]] | None = None,
                         time_panel: str = "collapsed", timeline: str = "sim_time",
                         max_size: int | None = None, isolate_network: bool | None = None,
                         timeout_s: float = 60.0) -> Path:
    """Open ``rrd_path`` in a headless rerun viewer and save a screenshot to ``out_png``.

    - ``time_s``: put the time cursor of ``timeline`` there (seconds on a duration timeline
      such as ``sim_time``, the number on a sequence timeline such as ``tick``);
      ``None``: at the end of the recording (the whole run drawn);
    - ``width`` x ``height``: the viewer's size in logical points (= pixels here: the headless
      viewer paints at 1 pixel per point);
    - ``view``: capture only the view with this name, origin (e.g. ``/scene``) or id, at its
      size in the recording's layout; ``None``: the whole viewer;
    - ``solo``: show only ``view``, filling the viewer (top, blueprint and selection panels
      hidden, the time panel as ``time_panel``: ``collapsed`` (one line with the time cursor),
      ``hidden`` or ``expanded``), and capture it (the view alone, without the time panel);
    - ``visual_bounds``: ``((x0, x1), (y0, y1))``: the part of a 2D ``view`` to show, in the
      view's coordinates (the scene's: world X, -Y; see ``recording.scene_bounds``);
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
    if (solo or visual_bounds is not None) and view is None:
        raise ScreenshotError("solo and visual_bounds need a view")
    if time_panel not in ("collapsed", "hidden", "expanded"):
        raise ScreenshotError(f"time_panel {time_panel!r}: collapsed, hidden or expanded")
    if visual_bounds is not None:
        (x0, x1), (y0, y1) = visual_bounds
        visual_bounds = ((float(x0), float(x1)), (float(y0), float(y1)))
    out.parent.mkdir(parents=True, exist_ok=True)

    from .recording import disable_analytics
    disable_analytics()

    opts = dict(time_s=time_s, width=width, height=height, view=view, solo=solo,
                visual_bounds=visual_bounds, time_panel=time_panel, timeline=timeline,
                max_size=max_size, timeout_s=timeout_s)
    if isolate_network is None:
        from bus_tools.host.netns import can_unshare, in_private_netns
        isolate_network = not in_private_netns() and can_unshare()
    if isolate_network:
        return _in_private_netns(rrd, out, **opts)
    with tempfile.TemporaryDirectory(prefix="moose-hil-shot-") as tmp:
        return _screenshot_here(rrd, out, tmp=Path(tmp), **opts)


def _in_private_netns(rrd: Path, out: Path, *, time_s, width, height, view, solo,
                      visual_bounds, time_panel, timeline, max_size, timeout_s) -> Path:
    """Run this module's command inside a private network namespace (viewer and client)."""
    from bus_tools.host.netns import private_netns_command
    argv = [sys.executable, "-m", "bus_tools.record.screenshot", str(rrd), str(out),
            "--width", str(width), "--height", str(height), "--timeline", timeline,
            "--timeout-s", str(timeout_s), "--time-panel", time_panel, "--no-isolate"]
    if time_s is not None:
        argv += ["--time-s", repr(float(time_s))]
    if view is not None:
        argv += ["--view", view]
    if solo:
        argv.append("--solo")
    if visual_bounds is not None:
        (x0, x1), (y0, y1) = visual_bounds
        argv.append("--bounds=" + ",".join(repr(v) for v in (x0, x1, y0, y1)))
    if max_size is not None:
        argv += ["--max-size", str(max_size)]
    env = {**os.environ, "RERUN_ANALYTICS": "0"}
    src = str(Path(__file__).resolve().parents[2])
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


def _solo_blueprint(current: dict[str, Any], view_id: str, *, visual_bounds, time_panel,
                    timeline: str) -> dict[str, Any]:
    """The recording's blueprint (JSON form) cut down to one view that fills the viewer."""
    key = f"/view/{view_id}"
    bp = {k: v for k, v in current.items() if k == key or k.startswith(key + "/")}
    root = str(uuid.uuid4())
    bp[f"/container/{root}"] = {"ContainerBlueprint": {
        "container_kind": "Tabs", "contents": [key], "active_tab": key, "visible": True}}
    bp["/viewport"] = {"ViewportBlueprint": {"auto_layout": False, "auto_views": False,
                                             "root_container": root}}
    for panel in ("top_panel", "blueprint_panel", "selection_panel"):
        bp[f"/{panel}"] = {"PanelBlueprint": {"state": "Hidden"}}
    bp["/time_panel"] = {"TimePanelBlueprint": {"state": time_panel.capitalize(),
                                                "play_state": "Paused", "timeline": timeline}}
    if visual_bounds is not None:
        bp.update(_bounds_entry(view_id, visual_bounds))
    return bp


def _bounds_entry(view_id: str, visual_bounds) -> dict[str, Any]:
    """The blueprint entry (JSON form) of a 2D view's visual bounds."""
    (x0, x1), (y0, y1) = visual_bounds
    return {f"/view/{view_id}/VisualBounds2D": {"VisualBounds2D": {"range": {
        "x_range": [x0, x1], "y_range": [y0, y1]}}}}


def _screenshot_here(rrd: Path, out: Path, *, time_s, width, height, view, solo, visual_bounds,
                     time_panel, timeline, max_size, timeout_s, tmp: Path) -> Path:
    from rerun.experimental import ViewerClient

    from .recording import rerun_executable

    port = _free_port()
    viewer_log = tmp / "viewer.log"
    cmd = [rerun_executable(), "--headless", "--window-size", f"{int(width)}x{int(height)}",
           "--bind", "127.0.0.1", "--port", str(port), "--hide-welcome-screen",
           "--memory-limit", "2GiB", str(rrd)]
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
        return _drive(client_cls=ViewerClient, proc=proc, port=port, fail=fail, rrd=rrd, out=out,
                      time_s=time_s, view=view, solo=solo, visual_bounds=visual_bounds,
                      time_panel=time_panel, timeline=timeline, max_size=max_size,
                      timeout_s=timeout_s)
    except ScreenshotError:
        raise
    except Exception as exc:  # the viewer went away mid-way, or refused a request
        if proc.poll() is not None:
            raise fail(f"{_explain(_tail(viewer_log))} (exit {proc.returncode})") from exc
        raise fail(f"driving the headless viewer failed: {type(exc).__name__}: {exc}") from exc
    finally:
        _stop(proc)


def _drive(*, client_cls, proc, port, fail, rrd, out, time_s, view, solo, visual_bounds, time_panel,
           timeline, max_size, timeout_s) -> Path:
    """Load, seek, lay out and capture, with a viewer listening on ``port``."""
    ViewerClient = client_cls
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    deadline = time.monotonic() + timeout_s
    while True:
        if proc.poll() is not None:
            raise RuntimeError("the viewer exited")
        try:
            client = ViewerClient.connect(url)
            client.get_state()
            break
        except Exception as exc:  # not listening yet
            if time.monotonic() > deadline:
                raise fail(f"the headless rerun viewer did not answer within {timeout_s:g} s "
                           f"({exc})") from exc
            time.sleep(0.25)

    while True:
        state = client.get_state()
        rec = next((r for r in state.recordings
                    if any(t.name == timeline and t.end is not None for t in r.timelines)),
                   None)
        names = {t.name: t for t in rec.timelines} if rec else {}
        if not state.loading and rec is not None:
            store_id = rec.store_id
            break
        if time.monotonic() > deadline:
            have = ", ".join(sorted({t.name for r in state.recordings
                                     for t in r.timelines})) or "none"
            raise fail(f"{rrd} did not load within {timeout_s:g} s (timeline {timeline!r} "
                       f"missing? timelines: {have})")
        time.sleep(0.25)
    if rec.location:
        client.set_location(rec.location)

    view_id = None
    if view is not None:
        # the recording's layout may take a frame or two to show up
        view_deadline = min(deadline, time.monotonic() + 5.0)
        while True:
            try:
                view_id = _find_view(client.get_state().views, view).view_id
                break
            except ScreenshotError:
                if time.monotonic() > view_deadline:
                    raise
                time.sleep(0.25)
    if solo or visual_bounds is not None:
        current = client.get_blueprint(store_id=store_id).blueprint
        if solo:
            new_bp = _solo_blueprint(current, view_id, visual_bounds=visual_bounds,
                                     time_panel=time_panel, timeline=timeline)
        else:
            new_bp = {**current, **_bounds_entry(view_id, visual_bounds)}
        client.set_blueprint(new_bp, store_id=store_id)
        while True:  # until the viewer shows the new layout
            views = client.get_state().views
            if not solo or [v.view_id for v in views] == [view_id]:
                break
            if time.monotonic() > view_deadline + 5.0:
                raise fail(f"the viewer did not take the layout with {view!r} alone "
                           f"(views: {[v.name for v in views]})")
            time.sleep(0.25)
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

    # the first paint after a seek may still be fetching chunks: paint once, then keep
    client.take_screenshot(view_id, max_size=max_size)
    time.sleep(0.5)
    png = client.take_screenshot(view_id, max_size=max_size)
    active = client.get_state().active_recording
    if active != store_id:
        raise fail(f"the viewer shows {active or 'no recording'}, not {store_id}")
    if not png.startswith(PNG_SIGNATURE):
        raise fail("the viewer returned no PNG")
    for report in (r for v in client.get_state().views for r in v.reports):
        log.warning("viewer: %s: %s", report.severity, report.summary)
    out.write_bytes(png)
    log.info("saved %s (%d bytes)", out, len(png))
    return out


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
    parser = argparse.ArgumentParser(prog="python -m bus_tools.record.screenshot",
                                     description="screenshot a saved .rrd in a headless viewer")
    parser.add_argument("rrd")
    parser.add_argument("out_png")
    parser.add_argument("--time-s", type=float, default=None,
                        help="time cursor on the timeline (s); default: the end")
    parser.add_argument("--width", type=int, default=1600)
    parser.add_argument("--height", type=int, default=1000)
    parser.add_argument("--timeline", default="sim_time")
    parser.add_argument("--view", default=None, help="capture only this view (name/origin)")
    parser.add_argument("--solo", action="store_true", help="show the view alone, full size")
    parser.add_argument("--bounds", default=None, metavar="X0,X1,Y0,Y1",
                        help="visual bounds of a 2D view")
    parser.add_argument("--time-panel", default="collapsed",
                        choices=("collapsed", "hidden", "expanded"))
    parser.add_argument("--max-size", type=int, default=None)
    parser.add_argument("--timeout-s", type=float, default=60.0)
    parser.add_argument("--no-isolate", action="store_true",
                        help="do not run the viewer in a private network namespace")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    bounds = None
    if args.bounds:
        try:
            x0, x1, y0, y1 = (float(v) for v in args.bounds.split(","))
        except ValueError:
            parser.error(f"--bounds {args.bounds!r}: four numbers X0,X1,Y0,Y1")
        bounds = ((x0, x1), (y0, y1))
    try:
        path = screenshot_recording(args.rrd, args.out_png, time_s=args.time_s, width=args.width,
                                    height=args.height, view=args.view, solo=args.solo,
                                    visual_bounds=bounds, time_panel=args.time_panel,
                                    timeline=args.timeline,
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
