"""``motorid view``: open a session's recording in the Rerun viewer (or serve the web viewer).

The viewer runs as a child process. It is ended on every way out of the command: Ctrl+C,
SIGTERM, SIGHUP, an error of its own, and (on Linux) even when this process is killed,
through the kernel's parent-death signal. ``--web`` takes free ports where the asked ones
are taken, waits until the server answers, and prints the address that opens the
recording (``?url=`` names the gRPC server), not Rerun's welcome page.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any
from urllib.parse import quote

from motorid.argtypes import tcp_port
from motorid.cli.common import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, EXIT_USAGE, err

__all__ = ["add_parser", "cmd", "viewer_url", "free_port", "EXIT_TERMINATED", "EXIT_HANGUP"]

EXIT_TERMINATED, EXIT_HANGUP = 128 + signal.SIGTERM, 128 + signal.SIGHUP
START_TIMEOUT = 60.0
"""Seconds the web viewer may take to answer before ``view --web`` gives up."""


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add ``view`` and its options."""
    v = sub.add_parser("view", help="open a session's recording in the Rerun viewer",
                       description="Open the recording of a session in the Rerun viewer "
                                   "(recording.rrd of a run, every part chunks/recording-*.rrd "
                                   "of a monitoring session), or with --web serve it on "
                                   "127.0.0.1 and print the address that opens it in a "
                                   "browser. --from/--to show a time range of the session. "
                                   "Ctrl+C (or SIGTERM) stops the viewer.")
    v.add_argument("session", help="session folder")
    v.add_argument("--from", dest="t_from", metavar="DURATION", type=_duration, default=None,
                   help="show from this far into the session, e.g. 1h (default: its start); "
                        "of a monitoring session only the parts of the recording that "
                        "overlap the range are opened")
    v.add_argument("--to", dest="t_to", metavar="DURATION", type=_duration, default=None,
                   help="show up to this far into the session, e.g. 90min (default: its "
                        "end)")
    v.add_argument("--web", action="store_true",
                   help="serve the web viewer on 127.0.0.1 instead of opening a window")
    v.add_argument("--port", type=tcp_port, default=9090,
                   help="--web: HTTP port of the web viewer (default 9090; a free one if "
                        "taken)")
    v.add_argument("--grpc-port", type=tcp_port, default=9876,
                   help="--web: port of the gRPC server the web viewer reads (default 9876; "
                        "a free one if taken)")
    v.set_defaults(func=cmd)


def _duration(text: str) -> float:
    from motorid.cli.monitor import parse_duration

    return parse_duration(text)


def viewer_url(web_port: int, grpc_port: int, host: str = "127.0.0.1") -> str:
    """The web viewer's address that opens the recording served on ``grpc_port``."""
    return f"http://{host}:{web_port}/?url=" + quote(f"rerun+http://{host}:{grpc_port}/proxy",
                                                      safe="")


def _port_free(port: int, host: str = "127.0.0.1") -> bool:
    with socket.socket() as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def free_port(host: str = "127.0.0.1", avoid: tuple[int, ...] = ()) -> int:
    """A TCP port nothing listens on now (chosen by the kernel)."""
    while True:
        with socket.socket() as s:
            s.bind((host, 0))
            port = s.getsockname()[1]
        if port not in avoid:
            return port


class _Stop(Exception):
    """SIGTERM or SIGHUP arrived: leave, ending the viewer."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _raise_stop(signum: int, frame: Any) -> None:
    raise _Stop(signum)


def _die_with_parent() -> None:  # pragma: no cover - runs in the child before exec
    """Linux: the child gets SIGTERM when this process dies, even by SIGKILL."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _end(proc: subprocess.Popen) -> None:
    """Stop the viewer: SIGTERM to its process group, SIGKILL after 5 s."""
    if proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, signal.SIGTERM)
    except ProcessLookupError:
        return
    try:
        proc.wait(timeout=5)
    except subprocess.TimeoutExpired:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait()


def _wait_listening(proc: subprocess.Popen, port: int, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            return False
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return True
        except OSError:
            time.sleep(0.1)
    return False


def _last_line(log: Any) -> str:
    log.seek(0)
    lines = [ln.strip() for ln in log.read().decode("utf-8", "replace").splitlines() if ln.strip()]
    return lines[-1] if lines else "no output"


def _ports(args: argparse.Namespace) -> tuple[int, int, list[str]]:
    notes = []
    web, grpc = args.port, args.grpc_port
    if web == grpc:
        raise ValueError(f"--port and --grpc-port are both {web}; give two different ports")
    if not _port_free(web):
        new = free_port(avoid=(grpc,))
        notes.append(f"port {web} is taken; the web viewer uses {new} instead")
        web = new
    if not _port_free(grpc):
        new = free_port(avoid=(web,))
        notes.append(f"port {grpc} is taken; the gRPC server uses {new} instead")
        grpc = new
    return web, grpc, notes


def _check_recording(rrd: Path) -> str | None:
    """Why ``rrd`` cannot be shown, or ``None``: only a regular file is handed to the
    viewer."""
    from motorid.safefile import open_regular

    try:
        with open_regular(rrd):
            return None
    except FileNotFoundError:
        return f"{rrd} not found; give a session folder made by `motorid run`"
    except OSError as e:
        return str(e)


def _crash_notes(folder: Path, meta: dict[str, Any], crashed: bool,
                 parts: list[Path]) -> list[str]:
    """What a crashed session's viewer should know; the parts of its recording that lost
    their footer (the one being written when it crashed) get it back."""
    from motorid.recording import RecordingError, has_footer, repair_recording

    if not crashed:
        return []
    n = meta["samples"]["received"]
    notes = [f"session {folder} crashed: {meta['error']}; {n} samples recorded "
             f"(`motorid fit {folder}` repairs the record)"]
    for part in parts:
        try:
            if not has_footer(part) and repair_recording(part):
                notes.append(f"{part.name} rewritten with its footer")
        except (OSError, RecordingError) as e:
            notes.append(f"{part.name} left as it is ({e})")
    return notes


def _plan(args: argparse.Namespace) -> tuple[Any, list[str]]:
    """The parts and views to open, and the notes to print.

    Raises
    ------
    motorid.view_range.RangeError, motorid.session.SessionError, FileNotFoundError
    """
    from motorid.recording import session_parts
    from motorid.session import SessionError, observed_meta
    from motorid.view_range import ViewPlan, plan_view

    folder = Path(args.session)
    try:
        meta, crashed = observed_meta(folder)
    except SessionError as e:
        if args.t_from is not None or args.t_to is not None:
            raise SessionError(f"{e}; a time range needs the session's record") from None
        parts = session_parts(folder, {})
        problem = _check_recording(parts[0].path if parts else folder / "recording.rrd")
        if problem:
            raise FileNotFoundError(problem) from None
        return ViewPlan(parts, (0.0, 0.0)), [f"the session's record cannot be read ({e}); "
                                             "showing the recording alone"]
    plan = plan_view(folder, meta, args.t_from, args.t_to)
    for part in plan.parts:
        problem = _check_recording(part.path)
        if problem:
            raise FileNotFoundError(problem)
    notes = _crash_notes(folder, meta, crashed, [p.path for p in plan.parts]) + plan.notes
    return plan, notes


def cmd(args: argparse.Namespace) -> int:
    """``motorid view``."""
    from motorid.session import SessionError
    from motorid.view_range import RangeError
    from motorid.viz import has_display, rerun_executable

    try:
        plan, notes = _plan(args)
    except (RangeError, SessionError, FileNotFoundError) as e:
        err(str(e))
        return EXIT_USAGE
    for note in notes:
        print(f"note: {note}", file=sys.stderr)
    with tempfile.TemporaryDirectory(prefix="motorid-view-") as tmp:
        files = [str(p.path) for p in plan.parts]
        if plan.blueprint is not None:
            rbl = Path(tmp) / "views.rbl"
            plan.blueprint.save("motorid", str(rbl))
            files.append(str(rbl))
        return _run_viewer(args, files, has_display, rerun_executable)


def _run_viewer(args: argparse.Namespace, files: list[str], has_display: Any,
                rerun_executable: Any) -> int:
    command = rerun_executable()
    url = None
    if args.web:
        try:
            web, grpc, notes = _ports(args)
        except ValueError as e:
            err(str(e))
            return EXIT_USAGE
        for note in notes:
            print(f"note: {note}", file=sys.stderr)
        command += ["--serve-web", "--bind", "127.0.0.1", "--port", str(grpc),
                    "--web-viewer-port", str(web), *files]
        url = (web, viewer_url(web, grpc))
    else:
        if not has_display():
            err("no display here to open the viewer; use `motorid view --web SESSION` and "
                "open the printed address in a browser")
            return EXIT_USAGE
        command += files
    previous = {s: signal.signal(s, _raise_stop) for s in (signal.SIGTERM, signal.SIGHUP)}
    proc = None
    with tempfile.TemporaryFile() as log:
        try:
            proc = subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=log,
                                    stderr=subprocess.STDOUT, start_new_session=True,
                                    preexec_fn=_die_with_parent if sys.platform == "linux"
                                    else None)
            if url is not None:
                if not _wait_listening(proc, url[0], START_TIMEOUT):
                    err(f"the web viewer did not start: {_last_line(log)}")
                    return EXIT_FAILED
                print(f"web viewer: {url[1]}", flush=True)
                print("open that address in a browser; Ctrl+C stops the viewer",
                      file=sys.stderr, flush=True)
            code = proc.wait()
            if code != 0:
                err(f"the viewer ended with exit code {code}: {_last_line(log)}")
                return EXIT_FAILED
            return EXIT_OK
        except KeyboardInterrupt:
            return EXIT_INTERRUPTED
        except _Stop as stop:
            return EXIT_TERMINATED if stop.signum == signal.SIGTERM else EXIT_HANGUP
        except OSError as e:
            err(f"the viewer cannot be started: {e}")
            return EXIT_FAILED
        finally:
            if proc is not None:
                _end(proc)
            for s, handler in previous.items():
                signal.signal(s, handler)
