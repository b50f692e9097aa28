"""Reviewing a run's recording: rerun's native viewer, or its web viewer served on this machine.

``surgapp review RUN --web`` starts ``rerun --web-viewer`` on 127.0.0.1, which serves the recording over
gRPC (``grpc_port``) and the viewer's page on an internal port; surgapp serves that page on ``web_port``
through a small proxy.  The page that shows the recording is the viewer's page with the gRPC proxy in its
``url`` parameter; the bare page is rerun's welcome screen.

Telemetry: rerun programs start with analytics off (``surgapp.telemetry``), but the web viewer running in
the browser reports usage to rerun's server whatever that setting says (rerun 0.41).  The proxy therefore
sends the page with a Content-Security-Policy under which the browser connects only to this machine's
viewer and gRPC ports (no usage reports, no web fonts), unless the user opted in
(``SURGAPP_RERUN_ANALYTICS=1``).
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import quote

from surgapp.errors import ConfigError, SurgappError
from surgapp.telemetry import analytics_opted_in, rerun_command, rerun_env

HOST = "127.0.0.1"


def web_viewer_url(web_port: int = 9090, grpc_port: int = 9876, host: str = HOST) -> str:
    """The web viewer page that loads the recording served on ``grpc_port``."""
    return f"http://{host}:{web_port}?url={quote(f'rerun+http://{host}:{grpc_port}/proxy', safe='')}"


def serve_web(rrd: Path, *, web_port: int = 9090, grpc_port: int = 9876, ready_timeout: float = 60.0) -> int:
    """Serve ``rrd`` in rerun's web viewer until Ctrl-C or SIGTERM; prints the URL on stdout once both
    servers accept connections.  Returns 0 when stopped by the user, else rerun's exit code."""
    for port, flag in ((web_port, "--port"), (grpc_port, "--grpc-port")):
        if not _port_free(port):
            raise ConfigError(f"{flag} {port}: the port is in use on {HOST} (another viewer?); choose another, "
                              f"e.g. {flag} {port + 1}")
    upstream = _free_port()
    cmd = rerun_command() + ["--web-viewer", "--bind", HOST, "--web-viewer-port", str(upstream),
                             "--port", str(grpc_port), str(rrd)]
    env = rerun_env()
    # its own process group: the `rerun` wrapper starts the viewer binary as a child, and both must stop with us
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    tail: list[str] = []
    threading.Thread(target=_keep_tail, args=(proc, tail), daemon=True).start()
    previous = _stop_on_sigterm()
    page: ThreadingHTTPServer | None = None
    try:
        _wait_ready(proc, (upstream, grpc_port), ready_timeout, tail)
        policy = None if analytics_opted_in(env) else local_only_policy(grpc_port)
        page = _page_server(web_port, upstream, policy)
        threading.Thread(target=page.serve_forever, daemon=True).start()
        print(f"serving {rrd} (Ctrl-C to stop); open:", file=sys.stderr, flush=True)
        print(web_viewer_url(web_port, grpc_port), flush=True)
        return proc.wait()
    except KeyboardInterrupt:
        return 0
    finally:
        if page is not None:
            page.shutdown()
            page.server_close()
        _stop_group(proc)
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _stop_group(proc: subprocess.Popen) -> None:
    """End the viewer's whole process group (the wrapper and the binary it started), politely first."""
    for sig, wait_s in ((signal.SIGTERM, 10.0), (signal.SIGKILL, 5.0)):
        try:
            os.killpg(proc.pid, sig)
        except (ProcessLookupError, PermissionError):
            break
        try:
            proc.wait(wait_s)
        except subprocess.TimeoutExpired:
            continue
        try:  # the wrapper is gone; make sure nothing of its group is left behind
            os.killpg(proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        break


def open_viewer(rrd: Path) -> None:
    """Open ``rrd`` in rerun's native viewer, detached from this process."""
    subprocess.Popen(rerun_command() + [str(rrd)], env=rerun_env(), start_new_session=True)


def local_only_policy(grpc_port: int, host: str = HOST) -> str:
    """The Content-Security-Policy that lets the viewer page reach only its own origin and the recording."""
    return (f"connect-src 'self' http://{host}:{grpc_port} data: blob:; font-src 'self' data:; "
            f"style-src 'self' 'unsafe-inline'; img-src 'self' data: blob:")


def _page_server(port: int, upstream: int, policy: str | None) -> ThreadingHTTPServer:
    """An HTTP server on ``port`` passing GET requests to rerun's viewer server on ``upstream``, adding
    ``policy`` as the Content-Security-Policy of every response."""

    class Handler(BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # noqa: N802 - the http.server name
            request = urllib.request.Request(f"http://{HOST}:{upstream}{self.path}", headers={
                k: v for k, v in self.headers.items() if k.lower() in ("accept", "range")})
            try:
                response = urllib.request.urlopen(request, timeout=60)
            except urllib.error.HTTPError as exc:
                response = exc
            except OSError as exc:
                self.send_error(502, f"rerun's viewer server did not answer: {exc}")
                return
            with response:
                html = policy is not None and response.headers.get_content_type() == "text/html"
                body = _without_remote_links(response.read()) if html else None
                self.send_response(response.status)
                for key, value in response.headers.items():
                    if key.lower() not in ("connection", "transfer-encoding", "content-security-policy") and not (
                            body is not None and key.lower() == "content-length"):
                        self.send_header(key, value)
                if policy:
                    self.send_header("Content-Security-Policy", policy)
                if body is not None:
                    self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                if body is not None:
                    self.wfile.write(body)
                else:
                    shutil.copyfileobj(response, self.wfile, 1 << 20)

        def log_message(self, format: str, *args: object) -> None:  # noqa: A002 - quiet: no access log
            pass

    server = ThreadingHTTPServer((HOST, port), Handler)
    server.daemon_threads = True
    return server


_REMOTE_LINK = re.compile(rb"<link\b[^>]*\bhref=\"https?://[^\"]*\"[^>]*>", re.IGNORECASE)


def _without_remote_links(page: bytes) -> bytes:
    """The viewer page without its links to other sites (web fonts and their preconnects, which a browser
    opens whatever the Content-Security-Policy says); the viewer falls back to its own fonts."""
    return _REMOTE_LINK.sub(b"", page)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((HOST, 0))
        return s.getsockname()[1]


def _port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((HOST, port))
        except OSError:
            return False
    return True


def _wait_ready(proc: subprocess.Popen, ports: tuple[int, ...], timeout: float, tail: list[str]) -> None:
    t0 = time.monotonic()
    pending = list(ports)
    while pending:
        if proc.poll() is not None:
            raise SurgappError(f"the rerun web viewer exited ({proc.returncode}) before serving: "
                               f"{' | '.join(tail[-3:]) or 'no output'}")
        if time.monotonic() - t0 > timeout:
            raise SurgappError(f"the rerun web viewer did not listen on ports {pending} within {timeout:.0f} s")
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.settimeout(0.5)
            if s.connect_ex((HOST, pending[0])) == 0:
                pending.pop(0)
                continue
        time.sleep(0.1)


def _keep_tail(proc: subprocess.Popen, tail: list[str]) -> None:
    """Drain rerun's log (so its pipe never fills) keeping the last lines for an error message."""
    for line in proc.stderr or ():
        tail.append(line.strip())
        del tail[:-20]


def _stop_on_sigterm() -> object:
    """SIGTERM ends the review like Ctrl-C (so the rerun child is stopped too); main thread only."""
    if threading.current_thread() is not threading.main_thread():
        return None

    def stop(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    return signal.signal(signal.SIGTERM, stop)
