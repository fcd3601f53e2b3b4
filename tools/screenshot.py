"""Make ``docs/screenshot.png``: the rerun viewer showing a recording of the paper-law2 scenario.

``python -m teleop.tools.screenshot [--out docs/screenshot.png] [--time 14] [--size 1600x1000] [--reuse]``
simulates the scenario (:func:`teleop.tools.sim.simulate`), records it with the live sinks' layout
(:func:`teleop.tools.recording.record_trace`), opens it in the native viewer run headless on a
software Vulkan device (once: ``apt-get install -y mesa-vulkan-drivers``; without lavapipe the
viewer fails with "Failed to get render context")::

    CI=1 WGPU_BACKEND=vulkan rerun --headless --window-size 1600x1000 --port 9877 \\
        --memory-limit 25% --hide-welcome-screen

and through its control API (``rerun.experimental.ViewerClient``) pauses at ``--time`` s of
``station_time`` and saves the PNG, checked not blank and palette-quantised over 600 KB. The
viewer runs in its own process group (the venv's ``rerun`` wraps the real binary) and is
terminated with it; ``CI=1`` is one of rerun's analytics switches.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from teleop.shared.core.scenario import load_scenario
from teleop.shared.runtime.cli import command_parser
from teleop.shared.runtime.telemetry.viewer import disable_analytics, rerun_executable
from teleop.tools.recording import record_trace

MAX_BYTES = 600_000


def capture(rrd: Path, png: Path, *, at: float, size: str, port: int, settle: float) -> None:
    """Open ``rrd`` in a headless viewer, pause at ``at`` s of station time, save ``png``."""
    from rerun.experimental import ViewerClient

    cli = rerun_executable()
    if cli is None:
        raise SystemExit("screenshot: the `rerun` executable is not installed")
    env = dict(os.environ, CI="1", WGPU_BACKEND=os.environ.get("WGPU_BACKEND", "vulkan"), RERUN_APP_ONLY="true")
    cmd = [cli, "--headless", "--window-size", size, "--port", str(port), "--memory-limit", "25%"]
    log = open(rrd.parent / "viewer.log", "wb")  # noqa: SIM115 - closed in the finally below
    # own process group: the venv's `rerun` is a wrapper that starts the real binary as a child
    viewer = subprocess.Popen([*cmd, "--hide-welcome-screen"], env=env, stdout=log, stderr=log, start_new_session=True)
    try:
        client = None
        for _ in range(60):  # the gRPC server comes up in well under a second; software GPU init takes longer
            try:
                client = ViewerClient(f"rerun+http://127.0.0.1:{port}/proxy")
                break
            except ConnectionError:
                if viewer.poll() is not None:
                    raise SystemExit(f"screenshot: the headless viewer exited ({viewer.returncode})") from None
                time.sleep(0.5)
        if client is None:
            raise SystemExit("screenshot: the headless viewer did not come up")
        client.open(str(rrd.resolve()))
        time.sleep(settle)
        client.set_time("station_time", duration=at, play_state="paused")
        time.sleep(settle)
        png.parent.mkdir(parents=True, exist_ok=True)
        client.save_screenshot(str(png.resolve()))
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(viewer.pid, signal.SIGTERM)
        try:
            viewer.wait(timeout=10)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(viewer.pid, signal.SIGKILL)
            viewer.wait()
        log.close()


def check_and_shrink(png: Path) -> None:
    from PIL import Image, ImageStat

    with Image.open(png) as im:
        rgb = im.convert("RGB")
        spread = max(ImageStat.Stat(rgb).stddev)
        if spread < 10.0:
            raise SystemExit(f"screenshot: {png} looks blank (pixel stddev {spread:.1f})")
        if png.stat().st_size > MAX_BYTES:
            rgb.quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(png, optimize=True)


def build_parser() -> argparse.ArgumentParser:
    parser = command_parser(
        "python -m teleop.tools.screenshot",
        "Make docs/screenshot.png: the headless native rerun viewer (software Vulkan, no display) showing a "
        "simulated recording of the paper-law2 scenario at one instant.",
        "python -m teleop.tools.screenshot --out docs/screenshot.png --time 14",
    )
    parser.add_argument("--out", type=Path, default=Path("docs/screenshot.png"), help="the PNG to write")
    parser.add_argument(
        "--rrd", type=Path, default=Path("out/screenshot/paper-law2.rrd"), help="the recording (made unless --reuse)"
    )
    parser.add_argument("--scenario", default="paper-law2", help="scenario name or path")
    parser.add_argument("--time", type=float, default=14.0, help="station time shown (s)")
    parser.add_argument("--size", default="1600x1000", help="viewer size in logical points")
    parser.add_argument("--port", type=int, default=9877, help="the viewer's port")
    parser.add_argument("--settle", type=float, default=4.0, help="seconds to let the viewer load and paint")
    parser.add_argument("--reuse", action="store_true", help="use an existing --rrd instead of simulating")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    disable_analytics()
    made_rrd = not (args.reuse and args.rrd.exists())
    if made_rrd:
        from teleop.tools.sim import simulate

        scenario = load_scenario(args.scenario)
        trace, _ = simulate(scenario)
        record_trace(trace, args.rrd, session=f"{args.scenario}-sim", scenario=scenario)
    capture(args.rrd, args.out, at=args.time, size=args.size, port=args.port, settle=args.settle)
    check_and_shrink(args.out)
    made = f"wrote {args.rrd}, " if made_rrd else ""
    print(
        f"screenshot: {made}wrote {args.out} ({args.out.stat().st_size // 1000} KB) from {args.rrd} "
        f"(the viewer's log: {args.rrd.parent / 'viewer.log'})",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
