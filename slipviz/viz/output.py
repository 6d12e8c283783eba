"""Where a slipviz command sends its Rerun data: one output, parsed and checked once.

`view`, `replay`, `label review` and `evaluate --rerun` all take their output
options through :meth:`RerunOutput.choose`, so the same words give the same
rules and the same one-line errors everywhere:

- ``--save FILE.rrd``: one trial (or one report) in one file, written atomically;
- ``--save FOLDER``: one ``<trial_id>.rrd`` per trial and the blueprint as ``slipviz.rbl``;
- ``--spawn``: a native viewer on this machine (refused at once without a display; one that exits as it
  starts, e.g. on a DISPLAY without an X server, stops the command with its reason);
- ``--serve-web``: a gRPC server for a web viewer, served until Ctrl-C, on this machine only (127.0.0.1)
  unless ``--bind ADDRESS`` names another interface (``0.0.0.0``: every one);
- ``--connect URL``: a viewer that already runs (``rerun+http://HOST:PORT/proxy``): checked before any work.

Nothing waits on a viewer for ever: every call that does (the spawn, the flush and close of a live stream)
gives up after a few seconds with one line, and runs off the main thread so that Ctrl-C always ends it.
"""

from __future__ import annotations

import ipaddress
import os
import re
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence
from urllib.parse import urlsplit

import rerun as rr
import rerun.blueprint as rrb

from slipviz.errors import SlipvizError
from slipviz.viz.rrdfile import rerun_executable

KINDS: tuple[str, ...] = ("file", "folder", "spawn", "serve_web", "connect")
#: what the options are called on the command line, for messages
OPTION_NAMES = {"file": "--save FILE.rrd", "folder": "--save FOLDER", "spawn": "--spawn", "serve_web": "--serve-web",
                "connect": "--connect URL"}


class OutputError(SlipvizError):
    pass


#: where --serve-web's gRPC server (the logged data) listens unless --bind says otherwise: this machine only
DEFAULT_BIND = "127.0.0.1"
#: its port (Rerun's default)
GRPC_PORT = 9876


#: how long a viewer may take to accept a connection, or to take a trial's data, before the command gives up
VIEWER_TIMEOUT_S = 5.0
#: how long one trial's data may take to reach a live viewer and its stream to close (a local viewer takes well
#: under a second; rerun's own close waits for ever on an address that accepts and never answers)
FINISH_TIMEOUT_S = 10.0
#: how long a spawned viewer may take to listen on its port
SPAWN_TIMEOUT_S = 10.0
#: how long a spawned viewer that listens must stay up before it counts as started (one without a display
#: exits about 50 ms after it listens)
SPAWN_SETTLE_S = 0.5


def viewer_address(url: str) -> tuple[str, int]:
    """(host, port) of a viewer URL such as rerun+http://HOST:PORT/proxy (port 9876 when none is given)."""
    parts = urlsplit(url.replace("rerun+", "", 1))
    try:
        port = parts.port or GRPC_PORT
    except ValueError:
        raise OutputError(f"--connect {url!r}: the port is not a number; give rerun+http://HOST:PORT/proxy") from None
    if not parts.hostname:
        raise OutputError(f"--connect {url!r}: no host in it; give rerun+http://HOST:PORT/proxy")
    return parts.hostname, port


def refusal(host: str, port: int, timeout_s: float = VIEWER_TIMEOUT_S) -> str | None:
    """Why nothing accepts a connection at host:port within `timeout_s` ("connection refused", ...); None if something does."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return None
    except socket.timeout:
        return f"no answer within {timeout_s:.0f} s"
    except OSError as exc:
        return (exc.strerror or str(exc)).lower()


def _abandon_streams() -> None:
    """A stream call is left hanging in its thread: rerun's exit hook would flush it and wait for ever, so it goes."""
    unregister = getattr(rr, "unregister_shutdown", None)
    if unregister is not None:
        unregister()


#: what to do when a live viewer does not take the data
VIEWER_ADVICE = "check that a Rerun viewer runs there (`rerun --port {port}`), or use --save OUT and `slipviz open` it"


def bounded(call: Callable[[], None], timeout_s: float, what: str,
            advice: str = VIEWER_ADVICE.format(port=GRPC_PORT)) -> None:
    """Run a blocking Rerun call off the main thread: Ctrl-C still lands, and after `timeout_s` it is given up.

    An exception of the call comes back as an OutputError "`what`: ...; `advice`"; so does the timeout.
    """
    failure: list[BaseException] = []

    def run() -> None:
        try:
            call()
        except BaseException as exc:  # rerun raises RuntimeError for a severed or never-made connection
            failure.append(exc)

    worker = threading.Thread(target=run, name="slipviz-viewer-io", daemon=True)
    worker.start()
    worker.join(timeout_s)  # interruptible: Ctrl-C raises KeyboardInterrupt here
    if worker.is_alive():
        _abandon_streams()
        raise OutputError(f"{what}: no answer within {timeout_s:.0f} s; {advice}")
    if failure:
        _abandon_streams()
        detail = re.sub(r",? ?uri: \S+", "", str(failure[0]).splitlines()[0] if str(failure[0]) else type(failure[0]).__name__)
        raise OutputError(f"{what}: {detail}; {advice}")


def _display() -> str:
    """The display a native viewer opens on, as the environment names it."""
    if os.environ.get("WAYLAND_DISPLAY"):
        return f"WAYLAND_DISPLAY={os.environ['WAYLAND_DISPLAY']}"
    return f"DISPLAY={os.environ.get('DISPLAY', '')}"


class SpawnedViewer:
    """A native viewer started here, detached (it outlives the command) with its output kept to say why it died."""

    def __init__(self, port: int, memory_limit: str = "75%"):
        exe = rerun_executable()
        if exe is None:
            raise OutputError("--spawn: the rerun viewer binary is not on PATH (pip install rerun-sdk); use --save OUT")
        self.port = port
        self.log = tempfile.TemporaryFile()  # the viewer's own output: read back only when it dies
        self.process = subprocess.Popen(
            [exe, "--port", str(port), "--memory-limit", memory_limit, "--expect-data-soon"],
            stdin=subprocess.DEVNULL, stdout=self.log, stderr=self.log, start_new_session=True,  # Ctrl-C here leaves it open
            env={**os.environ, "RERUN_APP_ONLY": "true"})

    def reason(self) -> str:
        """The viewer's last error line, shortened (e.g. "Failed to open connection to X server")."""
        self.log.seek(0)
        text = re.sub(r"\x1b\[[0-9;]*m", "", self.log.read().decode("utf-8", "replace"))
        errors = [line for line in text.splitlines() if "error" in line.lower()]
        if not errors:
            return f"exit status {self.process.poll()}"
        return errors[-1].rsplit(": ", 1)[-1].strip()[:200]

    def died(self) -> str | None:
        """Why the viewer is gone ("...; DISPLAY=:99"), or None while it runs."""
        if self.process.poll() is None:
            return None
        return f"the viewer exited ({self.reason()}; {_display()})"

    def wait_started(self) -> None:
        """Until it listens and stays up SPAWN_SETTLE_S; OutputError with its reason when it exits or never listens."""
        deadline = time.monotonic() + SPAWN_TIMEOUT_S
        while refusal("127.0.0.1", self.port, 0.2) is not None:
            self._check_alive()
            if time.monotonic() > deadline:
                self.process.kill()
                raise OutputError(f"--spawn: the viewer did not listen on port {self.port} within {SPAWN_TIMEOUT_S:.0f} s; "
                                  "use --save OUT and open the file with `slipviz open`")
            time.sleep(0.05)
        settled = time.monotonic() + SPAWN_SETTLE_S
        while time.monotonic() < settled:
            self._check_alive()
            time.sleep(0.05)

    def _check_alive(self) -> None:
        why = self.died()
        if why is not None:
            raise OutputError(f"--spawn: {why}; use --save OUT (then `slipviz open` where a display works) or --serve-web")


#: the viewers this process spawned, by port: a second trial streams into the one the first started
_SPAWNED: dict[int, SpawnedViewer] = {}


def spawn_viewer(port: int = GRPC_PORT) -> str:
    """The URL of a native viewer on this machine's `port`: the one that runs there, else one started now."""
    if refusal("127.0.0.1", port, 0.5) is not None:  # nothing runs there: start one (as rr.spawn does)
        viewer = SpawnedViewer(port)
        _SPAWNED[port] = viewer
        viewer.wait_started()
    return f"rerun+http://127.0.0.1:{port}/proxy"


def check_bind(address: str) -> str:
    """`address` as an IP address to listen on ("localhost" is 127.0.0.1); OutputError otherwise."""
    text = "127.0.0.1" if address.strip().lower() == "localhost" else address.strip()
    try:
        return str(ipaddress.ip_address(text))
    except ValueError:
        raise OutputError(f"--bind {address!r}: not an IP address of this machine; give e.g. 127.0.0.1 (this machine "
                          "only, the default) or 0.0.0.0 (every interface)") from None


def serve_grpc(rec: rr.RecordingStream, bind: str, blueprint: rrb.Blueprint | None, port: int = GRPC_PORT) -> str:
    """Serve `rec` over gRPC on `bind`:`port` (rr.serve_grpc binds every interface); returns the viewer URL.

    The server lives as long as `rec`. A wildcard bind is reached as 127.0.0.1 here (or the host's name elsewhere).
    """
    _check_port_free(bind, port)
    sink = rr.GrpcServerSink(bind_ip=bind, port=port)
    rec.set_sinks(sink, default_blueprint=blueprint)
    ip = ipaddress.ip_address(bind)
    host = "127.0.0.1" if ip.is_unspecified else (f"[{ip}]" if ip.version == 6 else str(ip))
    return f"rerun+http://{host}:{port}/proxy"


def _check_port_free(bind: str, port: int) -> None:
    """OutputError (one line) when `port` is taken on `bind`: Rerun's server would log an error, serve nothing, and
    fail the command later with a traceback (measured with a viewer already on 9876)."""
    family = socket.AF_INET6 if ipaddress.ip_address(bind).version == 6 else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # a closing connection is no user
        try:
            probe.bind((bind, port))
        except OSError as exc:
            raise OutputError(f"--serve-web: port {port} on {bind} is in use ({exc.strerror}): another viewer or "
                              "slipviz serves there; stop it, or open that one with --connect") from None


#: where --serve-web serves the web viewer's page (Rerun's default)
WEB_PORT = 9090


def serve_web_page(url: str) -> str:
    """Serve Rerun's web viewer page, connected to the gRPC server at `url`; returns the page's address."""
    from urllib.parse import quote

    rr.serve_web_viewer(web_port=WEB_PORT, connect_to=url, open_browser=False)
    # renderer=webgl: headless and older browsers have no WebGPU
    return f"http://localhost:{WEB_PORT}/?url={quote(url, safe='')}&renderer=webgl"


def has_display() -> bool:
    """Whether a native viewer window can open here (X11 / Wayland on Linux; always elsewhere)."""
    if not sys.platform.startswith("linux"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


@dataclass(frozen=True)
class RerunOutput:
    kind: str
    path: Path | None = None
    url: str | None = None
    bind: str = DEFAULT_BIND  # --serve-web: the address its server listens on
    port: int = GRPC_PORT  # --spawn: the port of the viewer started (or found) on this machine

    @classmethod
    def choose(
        cls,
        *,
        save: Path | str | None = None,
        spawn: bool = False,
        serve_web: bool = False,
        connect: str | None = None,
        trials: int = 1,
        allowed: Sequence[str] = KINDS,
        bind: str | None = None,
        port: int = GRPC_PORT,
    ) -> "RerunOutput":
        """The one output the options name; a one-line OutputError for none, several or a bad one."""
        given = [name for name, on in (("save", save is not None), ("spawn", spawn), ("serve_web", serve_web),
                                       ("connect", connect is not None)) if on]
        offered = " | ".join(dict.fromkeys(OPTION_NAMES[k].split(" ")[0] + (" OUT" if k in ("file", "folder") else "")
                                           for k in allowed))
        if len(given) != 1:
            raise OutputError(f"choose exactly one output: {offered}")
        if bind is not None and not serve_web:
            raise OutputError(f"--bind {bind}: it is the address --serve-web listens on; add --serve-web or leave it out")
        if save is not None:
            path = Path(save)
            kind = "file" if path.suffix == ".rrd" else "folder"
            if kind == "folder" and "folder" not in allowed:
                raise OutputError(f"{path}: give a file name ending in .rrd for --save")
            if kind == "folder" and path.exists() and not path.is_dir():
                raise OutputError(f"{path}: exists and is not a folder; give a folder or a new path for --save")
            if kind == "file":
                from slipviz.atomic import check_output_file

                check_output_file(path, "Rerun recording", "trial.rrd")  # writable, a sane name: before any work
            output = cls(kind, path=path)
        elif spawn:
            output = cls("spawn", port=port)
        elif serve_web:
            output = cls("serve_web", bind=check_bind(bind) if bind is not None else DEFAULT_BIND)
        else:
            if not str(connect).startswith(("rerun+http://", "rerun+https://", "rerun://")):
                raise OutputError(f"--connect {connect!r}: not a viewer URL; give rerun+http://HOST:PORT/proxy")
            output = cls("connect", url=str(connect))
            others = [k for k in offered.split(" | ") if not k.startswith("--connect")]
            # before any work: a dead address is said at once, not after the trials are logged
            output.check_viewer(f"use {' or '.join(others)}" if others else "leave --connect out")
        if output.kind not in allowed:
            raise OutputError(f"{OPTION_NAMES[output.kind]} is not an output of this command; use {offered}")
        output.check_fits(trials, allowed)
        if output.kind == "spawn" and not has_display():
            hint = " or --serve-web (open the printed URL in a browser elsewhere)" if "serve_web" in allowed else ""
            raise OutputError(f"--spawn: no display here (DISPLAY / WAYLAND_DISPLAY unset); use --save OUT{hint}")
        return output

    def check_fits(self, trials: int, allowed: Sequence[str] = KINDS) -> None:
        """One .rrd file holds one trial: more go to a folder (OutputError otherwise)."""
        if self.kind == "file" and trials > 1 and "folder" in allowed:
            raise OutputError(f"{self.path}: {trials} trials do not fit one .rrd file; give a folder for --save (one <trial_id>.rrd each)")

    @property
    def saves(self) -> bool:
        return self.kind in ("file", "folder")

    def target(self, trial_id: str, used: set[str] | None = None) -> Path:
        """The .rrd file a trial is saved to; in a folder a capped, unique name (`used` collects the names taken)."""
        from slipviz.viz.rrdfile import trial_file_name

        if self.kind == "file":
            return self.path
        if self.kind == "folder":
            return self.path / trial_file_name(trial_id, set() if used is None else used)
        raise OutputError(f"{OPTION_NAMES[self.kind]} saves no file")

    def compare_target(self) -> Path:
        """Where the --compare overlay goes: X.compare.rrd beside a file X (never over a file nobody named), compare.rrd in a folder."""
        if self.kind == "file":
            return self.path.with_name(f"{self.path.stem}.compare.rrd")
        if self.kind == "folder":
            return self.path / "compare.rrd"
        raise OutputError(f"{OPTION_NAMES[self.kind]} saves no file")

    def check_viewer(self, instead: str = "use --spawn or --save OUT") -> None:
        """--connect: something accepts connections at the URL's address within seconds (OutputError otherwise,
        ending with `instead`: what else the command can do)."""
        host, port = viewer_address(self.url)
        why = refusal(host, port)
        if why is not None:
            raise OutputError(f"--connect {self.url}: no viewer answers at {host}:{port} ({why}); start one there "
                              f"(`rerun --port {port}`) or {instead}")

    def start_viewer(self) -> None:
        """Before any work: --spawn starts its viewer (or finds one on its port), --connect checks its address.

        Either fails in seconds with one line: a viewer that exits as it starts, an address nobody listens on.
        """
        if self.kind == "spawn":
            spawn_viewer(self.port)
        elif self.kind == "connect":
            self.check_viewer()

    def viewer_url(self) -> str:
        """The gRPC URL of the live viewer: a spawned one is started (or found on its port), a connected one's
        address is checked (it may have gone since the last trial)."""
        if self.kind == "spawn":
            return spawn_viewer(self.port)
        if self.kind == "connect":
            self.check_viewer()
            return self.url
        raise OutputError(f"{OPTION_NAMES[self.kind]} is not a live viewer")

    def viewer_sink(self):
        """The Rerun sink of the live viewer (`viewer_url`), to combine with a FileSink."""
        return rr.GrpcSink(self.viewer_url())

    def attach(self, rec: rr.RecordingStream, blueprint: rrb.Blueprint | None) -> None:
        """Send a live stream to a spawned or connected viewer (files are written by the savers)."""
        url = self.viewer_url()
        bounded(lambda: rec.connect_grpc(url, default_blueprint=blueprint), VIEWER_TIMEOUT_S, self._where(),
                VIEWER_ADVICE.format(port=viewer_address(url)[1]))

    def finish(self, rec: rr.RecordingStream) -> None:
        """Flush a live stream to its viewer and close it, within seconds; one-line OutputError when the viewer
        died or does not take the data (rerun's own flush and close wait for ever on a silent address)."""
        def flush_and_close() -> None:
            rec.flush(timeout_sec=VIEWER_TIMEOUT_S)
            rec.disconnect()

        try:
            port = self.port if self.kind == "spawn" else viewer_address(self.url)[1]
            bounded(flush_and_close, FINISH_TIMEOUT_S, self._where(), VIEWER_ADVICE.format(port=port))
        except OutputError:
            viewer = _SPAWNED.get(self.port) if self.kind == "spawn" else None
            why = viewer.died() if viewer is not None else None
            if why is not None:
                raise OutputError(f"--spawn: {why}; use --save OUT (then `slipviz open` where a display works) "
                                  "or --serve-web") from None
            raise

    def _where(self) -> str:
        """The viewer a live stream goes to, for messages."""
        if self.kind == "spawn":
            return f"--spawn: the viewer on port {self.port}"
        return f"--connect {self.url}"
