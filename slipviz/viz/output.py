"""Where a slipviz command sends its Rerun data: one output, parsed and checked once.

`view`, `replay`, `label review` and `evaluate --rerun` all take their output
options through :meth:`RerunOutput.choose`, so the same words give the same
rules and the same one-line errors everywhere:

- ``--save FILE.rrd``: one trial (or one report) in one file, written atomically;
- ``--save FOLDER``: one ``<trial_id>.rrd`` per trial and the blueprint as ``slipviz.rbl``;
- ``--spawn``: a native viewer on this machine (refused at once without a display);
- ``--serve-web``: a gRPC server for a web viewer, served until Ctrl-C, on this machine only (127.0.0.1)
  unless ``--bind ADDRESS`` names another interface (``0.0.0.0``: every one);
- ``--connect URL``: a viewer that already runs (``rerun+http://HOST:PORT/proxy``).
"""

from __future__ import annotations

import ipaddress
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import rerun as rr
import rerun.blueprint as rrb

from slipviz.errors import SlipvizError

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
    sink = rr.GrpcServerSink(bind_ip=bind, port=port)
    rec.set_sinks(sink, default_blueprint=blueprint)
    ip = ipaddress.ip_address(bind)
    host = "127.0.0.1" if ip.is_unspecified else (f"[{ip}]" if ip.version == 6 else str(ip))
    return f"rerun+http://{host}:{port}/proxy"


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
            output = cls("spawn")
        elif serve_web:
            output = cls("serve_web", bind=check_bind(bind) if bind is not None else DEFAULT_BIND)
        else:
            if not str(connect).startswith(("rerun+http://", "rerun+https://", "rerun://")):
                raise OutputError(f"--connect {connect!r}: not a viewer URL; give rerun+http://HOST:PORT/proxy")
            output = cls("connect", url=str(connect))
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

    def viewer_sink(self):
        """The Rerun sink of a live viewer (a spawned one is started here), to combine with a FileSink."""
        if self.kind == "spawn":
            rr.spawn(connect=False)
            return rr.GrpcSink()
        if self.kind == "connect":
            return rr.GrpcSink(self.url)
        raise OutputError(f"{OPTION_NAMES[self.kind]} is not a live viewer")

    def attach(self, rec: rr.RecordingStream, blueprint: rrb.Blueprint | None) -> None:
        """Send a live stream to a spawned or connected viewer (files are written by the savers)."""
        if self.kind == "spawn":
            rec.spawn(default_blueprint=blueprint)
        elif self.kind == "connect":
            rec.connect_grpc(self.url, default_blueprint=blueprint)
        else:
            raise OutputError(f"{OPTION_NAMES[self.kind]} is not a live viewer")
