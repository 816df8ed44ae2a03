"""``motorid view``: open a session's recording in the Rerun viewer (or serve the web viewer)."""

from __future__ import annotations

import argparse
import signal
import subprocess
from pathlib import Path

from motorid.argtypes import positive_int
from motorid.cli.common import EXIT_INTERRUPTED, EXIT_USAGE, err

__all__ = ["add_parser", "cmd"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add ``view`` and its options."""
    v = sub.add_parser("view", help="open a session's recording in the Rerun viewer",
                       description="Open recording.rrd of a session in the Rerun viewer.")
    v.add_argument("session", help="session folder")
    v.add_argument("--web", action="store_true",
                   help="serve the web viewer on 127.0.0.1 instead of opening a window")
    v.add_argument("--port", type=positive_int, default=9090,
                   help="--web: HTTP port of the web viewer (default 9090)")
    v.add_argument("--grpc-port", type=positive_int, default=9876,
                   help="--web: port of the gRPC server the web viewer reads (default 9876)")
    v.set_defaults(func=cmd)


def cmd(args: argparse.Namespace) -> int:
    """``motorid view``."""
    from motorid.viz import has_display, rerun_executable

    rrd = Path(args.session) / "recording.rrd"
    if not rrd.is_file():
        err(f"{rrd} not found; give a session folder made by `motorid run`")
        return EXIT_USAGE
    cmd = rerun_executable()
    if args.web:
        cmd += ["--serve-web", "--bind", "127.0.0.1", "--port", str(args.grpc_port),
                "--web-viewer-port", str(args.port), str(rrd)]
        print(f"serving the web viewer on http://127.0.0.1:{args.port} (Ctrl+C to stop)")
    else:
        if not has_display():
            err("no display here to open the viewer; use `motorid view --web SESSION` and "
                 "open the printed address in a browser")
            return EXIT_USAGE
        cmd.append(str(rrd))
    proc = subprocess.Popen(cmd)
    try:
        return proc.wait()
    except KeyboardInterrupt:
        proc.send_signal(signal.SIGINT)  # the viewer may not share our terminal
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        return EXIT_INTERRUPTED
