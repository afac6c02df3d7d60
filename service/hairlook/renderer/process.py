"""Run one hairpt command: JSON events from stdout, stderr kept, a time limit, cancellation, typed failures.

hairpt writes one JSON object per line on stdout (``progress``, ``preview``, ``done``, ``error``; docs/RENDERER.md)
and human text on stderr. ``run_hairpt`` is the only function in the package that starts the binary. The events a
caller follows (``progress``, ``preview``) are read here, by ``notify``, for the one-shot process and the warm
session (hairlook.renderer.session) alike.
"""

from __future__ import annotations

import ctypes
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np

from hairlook.renderer.errors import RENDERER_KINDS, RenderFailed, signal_name
from hairlook.renderer.locate import require_hairpt

STDERR_KEEP = 200     # last lines of stderr kept for error messages
TERM_GRACE_S = 5.0    # SIGTERM, then SIGKILL after this long
_PR_SET_PDEATHSIG = 1


def _load_prctl():
    """libc's prctl, looked up once here: the child between fork and exec may only call it."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        return ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None


_prctl = _load_prctl()


def _die_with_parent(parent: int) -> Callable[[], None] | None:
    """A preexec function: the renderer gets SIGKILL when the process that started it dies (a worker killed
    with -9 must not leave hairpt rendering for nobody). The spawning thread waits for hairpt, so it outlives
    it unless the whole process goes."""
    if _prctl is None:
        return None

    def setup() -> None:
        _prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        if os.getppid() != parent:   # the parent died before the request took effect
            os._exit(1)

    return setup


@dataclass(frozen=True)
class Progress:
    batch: int
    batches: int
    samples: int
    spp: int
    elapsed_s: float

    @property
    def fraction(self) -> float:
        """0..1 of the samples (of the batches when spp is unknown)."""
        if self.spp > 0:
            return min(1.0, self.samples / self.spp)
        return min(1.0, self.batch / self.batches) if self.batches > 0 else 0.0


@dataclass(frozen=True)
class Preview:
    """A progressive preview hairpt wrote after a batch (``--preview PATH``; serve's ``"preview"``): the frame so
    far, each pixel's mean over the ``samples`` it took. hairpt replaces the file (a rename) after a later batch,
    so read it in the callback: ``read()``, ``beauty()``."""

    path: Path
    samples: int
    batch: int
    width: int
    height: int

    def read(self) -> np.ndarray:
        """float32[H, W, 4]: the RGBA frame (little-endian float32, rows top to bottom). Raises OSError when the
        file is missing or not width x height x 16 bytes."""
        import numpy as np

        want = self.width * self.height * 16
        with open(self.path, "rb") as f:     # one open: a rename meanwhile leaves this frame readable
            data = f.read(want + 1)
        if len(data) != want:
            raise OSError(f"the preview {self.path} is {len(data)} bytes; {self.width} x {self.height} RGBA float32 "
                          f"is {want}")
        return np.frombuffer(data, dtype="<f4").reshape(self.height, self.width, 4).astype(np.float32)

    def beauty(self) -> np.ndarray:
        """float32[H, W, 3]: the frame's RGB, as read_beauty gives a finished render's."""
        return self.read()[..., :3]


@dataclass
class HairptRun:
    """A successful run: the ``done`` event (None for commands that print none), every event, stderr."""

    done: dict | None
    events: list[dict] = field(default_factory=list)
    stderr: str = ""
    seconds: float = 0.0
    stdout: str = ""          # the whole stdout, with capture_stdout (a document rather than event lines)


def _progress(ev: dict) -> Progress:
    return Progress(batch=int(ev.get("batch", 0)), batches=int(ev.get("batches", 0)),
                    samples=int(ev.get("samples", 0)), spp=int(ev.get("spp", 0)),
                    elapsed_s=float(ev.get("elapsed_s", 0.0)))


def _preview(ev: dict) -> Preview | None:
    """A ``preview`` event as a Preview; None when it names no file or no frame size (nothing to read)."""
    try:
        p = Preview(path=Path(str(ev["path"])), samples=int(ev.get("samples", 0)), batch=int(ev.get("batch", 0)),
                    width=int(ev["width"]), height=int(ev["height"]))
    except (KeyError, TypeError, ValueError):
        return None
    return p if p.width > 0 and p.height > 0 and str(ev["path"]) else None


def notify(ev: dict, on_progress: Callable[[Progress], None] | None,
           on_preview: Callable[[Preview], None] | None) -> None:
    """Hand a ``progress`` or ``preview`` event to its callback (any other event: nothing). A callback's exception
    propagates: the caller stops the render with it."""
    kind = ev.get("event")
    if kind == "progress" and on_progress is not None:
        on_progress(_progress(ev))
    elif kind == "preview" and on_preview is not None:
        p = _preview(ev)
        if p is not None:
            on_preview(p)


def parse_event(line: str) -> dict | None:
    """One stdout line of hairpt as an event object; None for a blank line or one that is not a JSON object."""
    line = line.strip()
    if not line:
        return None
    try:
        ev = json.loads(line)
    except json.JSONDecodeError:
        return None
    return ev if isinstance(ev, dict) else None


def exit_failure(rc: int | None, seconds: float, stderr: str, during: str = "") -> RenderFailed:
    """The failure of a renderer that ended with ``rc`` and no error event: ``signal`` (rc < 0) or ``protocol``."""
    what = f" ({during})" if during else ""
    if rc is not None and rc < 0:
        tail = stderr.strip().splitlines()[-3:]
        msg = f"renderer terminated by {signal_name(-rc)} after {seconds:.1f} s{what}"
        return RenderFailed("signal", msg + (": " + " | ".join(tail) if tail else ""), exit_code=rc,
                            seconds=seconds, stderr=stderr)
    return RenderFailed("protocol", (stderr.strip() or "no output") + f" (renderer exit code {rc}{what}, no error "
                        "event)", exit_code=rc, seconds=seconds, stderr=stderr)


def _kill_group(proc: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def _stop(proc: subprocess.Popen) -> None:
    """SIGTERM to the renderer's process group, SIGKILL if it is still there after TERM_GRACE_S."""
    _kill_group(proc, signal.SIGTERM)
    try:
        proc.wait(TERM_GRACE_S)
    except subprocess.TimeoutExpired:
        _kill_group(proc, signal.SIGKILL)


def run_hairpt(args: Sequence[str], *, exe: str | None = None, device: int | str | None = None,
               on_progress: Callable[[Progress], None] | None = None, timeout_s: float | None = None,
               cancel: threading.Event | None = None, env: dict[str, str] | None = None,
               capture_stdout: bool = False, on_preview: Callable[[Preview], None] | None = None) -> HairptRun:
    """Run ``hairpt ARGS [--device D]`` to the end. Raises RendererNotFound when there is no binary, and
    RenderFailed (kind: hairpt's own, or signal / timeout / canceled / protocol) when the run fails.

    ``timeout_s`` and ``cancel`` stop the run (SIGTERM to its process group, SIGKILL after TERM_GRACE_S).
    ``capture_stdout``: stdout is one document (``devices --json``), returned whole in ``HairptRun.stdout``.
    ``on_progress`` / ``on_preview``: called (in this thread) for every ``progress`` / ``preview`` event (a render
    with ``--preview PATH`` in ARGS writes previews)."""
    exe = exe or require_hairpt()
    cmd = [exe, *map(str, args)]
    if device is not None:
        cmd += ["--device", str(device)]
    t0 = time.monotonic()
    try:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, bufsize=1,
                                start_new_session=True, env=env, preexec_fn=_die_with_parent(os.getpid()))
    except OSError as e:
        raise RenderFailed("protocol", f"cannot run the renderer {exe}: {e}", exit_code=None) from e
    err_lines: deque[str] = deque(maxlen=STDERR_KEEP)
    pump = threading.Thread(target=lambda: err_lines.extend(proc.stderr), daemon=True)  # type: ignore[arg-type]
    pump.start()
    stopped: list[str] = []       # why this side stopped the run ('timeout' / 'canceled'), if it did
    finished = threading.Event()

    def watch() -> None:
        deadline = None if timeout_s is None else t0 + timeout_s
        while not finished.is_set():
            if cancel is not None and cancel.is_set():
                stopped.append("canceled")
            elif deadline is not None and time.monotonic() >= deadline:
                stopped.append("timeout")
            if stopped:
                _kill_group(proc, signal.SIGTERM)
                if not finished.wait(TERM_GRACE_S):
                    _kill_group(proc, signal.SIGKILL)
                return
            finished.wait(0.05)

    watcher = None
    if timeout_s is not None or cancel is not None:
        watcher = threading.Thread(target=watch, daemon=True)
        watcher.start()
    events: list[dict] = []
    done = error = None
    out_lines: list[str] = []
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            if capture_stdout:
                out_lines.append(line)
                if not line.startswith('{"event"'):
                    continue
            ev = parse_event(line)
            if ev is None:
                if line.strip() and not capture_stdout:
                    err_lines.append(line.strip() + "\n")   # not an event: keep it with the diagnostics
                continue
            events.append(ev)
            kind = ev.get("event")
            notify(ev, on_progress, on_preview)
            if kind == "done":
                done = ev
            elif kind == "error":
                error = ev
    except BaseException:     # interrupted (Ctrl-C, SIGTERM turned into an exception, a callback's error)
        _stop(proc)
        raise
    finally:
        rc = proc.wait()
        finished.set()
        pump.join(timeout=5)
        if watcher is not None:
            watcher.join(timeout=TERM_GRACE_S + 1)
    secs = time.monotonic() - t0
    stderr = "".join(err_lines)
    if stopped:
        what = (f"time limit of {timeout_s:g} s" if stopped[0] == "timeout" else "canceled")
        raise RenderFailed(stopped[0], f"renderer stopped after {secs:.1f} s: {what}", exit_code=rc,
                           seconds=secs, stderr=stderr)
    if rc < 0:
        raise exit_failure(rc, secs, stderr)
    if rc != 0:
        if error is not None and error.get("kind") in RENDERER_KINDS:
            raise RenderFailed(str(error["kind"]), str(error.get("message", "")), exit_code=rc, seconds=secs,
                               stderr=stderr)
        raise exit_failure(rc, secs, stderr)
    return HairptRun(done=done, events=events, stderr=stderr, seconds=secs, stdout="".join(out_lines))
