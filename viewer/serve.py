"""Showing a saved recording: the web viewer on 127.0.0.1 (CONTRACT §7), or the native viewer.

The ``rerun`` CLI that ships in rerun-sdk serves the file: it takes ``--bind`` (the SDK's
``serve_grpc`` does not), so both the gRPC and the HTTP port listen on 127.0.0.1 only; reach
them from another machine with ``ssh -L 9090:127.0.0.1:9090 -L 9876:127.0.0.1:9876``.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

from tacodata.errors import TacoError

HOST = "127.0.0.1"


def rerun_cli() -> list[str]:
    """The rerun CLI of the installed rerun-sdk (next to this Python, else on PATH)."""
    here = Path(sys.executable).parent / "rerun"
    found = str(here) if here.is_file() else shutil.which("rerun")
    if not found:
        raise TacoError("the rerun CLI (from rerun-sdk) was not found next to this Python or on PATH")
    return [found]


def web_command(rrd: Path, *, web_port: int, grpc_port: int) -> list[str]:
    return [*rerun_cli(), "--serve-web", "--bind", HOST, "--port", str(grpc_port),
            "--web-viewer-port", str(web_port), str(rrd)]


def web_url(web_port: int, grpc_port: int) -> str:
    return f"http://{HOST}:{web_port}/?url=rerun%2Bhttp%3A%2F%2F{HOST}%3A{grpc_port}%2Fproxy"


def serve_web(rrd: Path, *, web_port: int = 9090, grpc_port: int = 9876, console=None) -> None:
    """Serve ``rrd`` to the web viewer until Ctrl-C (blocking)."""
    for name, port in (("--web-port", web_port), ("--grpc-port", grpc_port)):
        if not 0 < port < 65536:
            raise TacoError(f"{name} {port}: not a TCP port")
    if web_port == grpc_port:
        raise TacoError(f"--web-port and --grpc-port are both {web_port}")
    proc = subprocess.Popen(web_command(rrd, web_port=web_port, grpc_port=grpc_port),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    if console is not None:
        console.print(f"web viewer: [bold]{web_url(web_port, grpc_port)}[/bold]  (Ctrl-C to stop)")
    try:
        rc = proc.wait()
    except KeyboardInterrupt:
        proc.terminate()
        proc.wait(timeout=10)
        return
    if rc != 0:
        err = (proc.stderr.read() if proc.stderr else "").strip().splitlines()
        raise TacoError(f"rerun web viewer on {HOST}:{web_port}/{grpc_port} stopped (exit {rc}): "
                        f"{err[-1] if err else 'no message'}")


def open_native(rrd: Path) -> None:
    """Open ``rrd`` in the native viewer and wait until it is closed."""
    rc = subprocess.call([*rerun_cli(), str(rrd)])
    if rc != 0:
        raise TacoError(f"the native rerun viewer exited with status {rc}; try --web or --save FILE.rrd")
