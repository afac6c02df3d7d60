"""A warm renderer: one long-lived ``hairpt serve`` per device, supervised from Python.

The process creates its Vulkan instance, device and pipelines once and keeps the geometry of recent scenes on the
device (by the prepared scene's ``geometry_key``), so a job pays for its render, not for start-up, pipeline
creation, uploads and BLAS builds it already did. The protocol (JSON lines on stdin and stdout, docs/RENDERER.md
"The warm renderer") is known here and nowhere else: callers see ``RendererSession.render``, which behaves like
``run_hairpt(["render", ...])``: the same progress and previews, the same ``HairptRun``, the same typed
``RenderFailed``.

Faults cost one attempt, never the session:

* a crash (kill -9, a segfault) or an exit after a fatal error fails the render in progress with kind ``signal``
  (or hairpt's own kind); the next render starts a new process;
* a cancel or the time limit sends ``cancel``; the renderer stops at its next stage or batch boundary. If it has
  not answered within ``CANCEL_GRACE_S`` (a long batch), the process is killed and restarted, so a cancel always
  takes effect within a second;
* a render that fails with a kind (bad scene, out of memory) leaves the process running.
"""

from __future__ import annotations

import itertools
import json
import os
import queue
import signal
import subprocess
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

from hairlook.renderer.errors import RENDERER_KINDS, RenderFailed
from hairlook.renderer.locate import require_hairpt
from hairlook.renderer.process import (
    STDERR_KEEP,
    HairptRun,
    Preview,
    Progress,
    _die_with_parent,
    exit_failure,
    notify,
    parse_event,
)

PROTOCOL = 1
START_TIMEOUT_S = 60.0       # from spawning to the ready line (instance and device creation)
WARM_UP_TIMEOUT_S = 900.0    # every pipeline compiled once: minutes on lavapipe with an empty shader cache
CANCEL_GRACE_S = 0.5         # a cancel not answered within this is enforced by killing the process
REPLY_TIMEOUT_S = 30.0       # stats, clear_cache, shutdown


class _Spawner:
    """Starts renderer processes from one long-lived thread. The renderer gets SIGKILL when the thread that
    started it ends (PR_SET_PDEATHSIG follows the thread), so no caller's short-lived thread may start it."""

    def __init__(self) -> None:
        self._requests: queue.Queue = queue.Queue()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()

    def popen(self, cmd: list[str], env: dict[str, str] | None) -> subprocess.Popen:
        with self._lock:
            if self._thread is None or not self._thread.is_alive():
                self._thread = threading.Thread(target=self._run, name="hairpt-spawner", daemon=True)
                self._thread.start()
        reply: queue.Queue = queue.Queue(maxsize=1)
        self._requests.put((cmd, env, reply))
        ok, value = reply.get()
        if not ok:
            raise value
        return value

    def _run(self) -> None:
        while True:
            cmd, env, reply = self._requests.get()
            try:
                proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                        text=True, bufsize=1, start_new_session=True, env=env,
                                        preexec_fn=_die_with_parent(os.getpid()))
            except OSError as e:
                reply.put((False, e))
            else:
                reply.put((True, proc))


_spawner = _Spawner()
_EOF = object()


class RendererSession:
    """One ``hairpt serve`` on ``device``, started on first use (or by ``start``) and restarted after a fault.

    One request at a time (a worker renders one job at a time); thread-safe. ``scene_cache_bytes``: the
    renderer's geometry cache budget (None: its default, a quarter of the device's memory). ``warm_up``: compile
    and trace every pipeline before the first job, so no job pays the cold compile."""

    def __init__(self, *, device: int | str | None = None, exe: str | None = None,
                 pipeline_cache: str | Path | None = None, scene_cache_bytes: int | None = None,
                 env: dict[str, str] | None = None, warm_up: bool = True):
        self.device, self.exe, self.env = device, exe, env
        self.pipeline_cache = Path(pipeline_cache) if pipeline_cache is not None else None
        self.scene_cache_bytes = scene_cache_bytes
        self.warm_up = warm_up
        self.starts = 0                      # processes started (1 + restarts)
        self.ready: dict[str, Any] | None = None        # the ready line of the current process
        self.warmed_up: dict[str, Any] | None = None    # its warm-up's answer
        self._proc: subprocess.Popen | None = None
        self._events: queue.Queue = queue.Queue()
        self._stderr: deque[str] = deque(maxlen=STDERR_KEEP)
        self._stderr_count = 0
        self._lock = threading.RLock()
        self._ids = itertools.count(1)
        self._t_start = 0.0

    # ------------------------------------------------------------------------------------------ lifecycle
    @property
    def pid(self) -> int | None:
        proc = self._proc
        return proc.pid if proc is not None and proc.poll() is None else None

    @property
    def alive(self) -> bool:
        return self.pid is not None

    def start(self) -> dict[str, Any]:
        """Start the process (if it is not running) and warm it up; returns its ready line."""
        with self._lock:
            if not self.alive:
                self._spawn()
            assert self.ready is not None
            return self.ready

    def _spawn(self) -> None:
        self._discard()
        exe = self.exe or require_hairpt()
        cmd = [exe, "serve"]
        if self.device is not None:
            cmd += ["--device", str(self.device)]
        if self.pipeline_cache is not None:
            self.pipeline_cache.mkdir(parents=True, exist_ok=True)
            cmd += ["--pipeline-cache", str(self.pipeline_cache)]
        if self.scene_cache_bytes is not None:
            cmd += ["--scene-cache-bytes", str(int(self.scene_cache_bytes))]
        self._t_start = time.monotonic()
        try:
            proc = _spawner.popen(cmd, self.env)
        except OSError as e:
            raise RenderFailed("protocol", f"cannot run the renderer {exe}: {e}", exit_code=None) from e
        self._proc = proc
        self._events = queue.Queue()
        self.starts += 1
        events = self._events
        threading.Thread(target=self._read_stdout, args=(proc, events), name=f"hairpt-{proc.pid}-out",
                         daemon=True).start()
        threading.Thread(target=self._read_stderr, args=(proc,), name=f"hairpt-{proc.pid}-err",
                         daemon=True).start()
        self.ready = self._wait_for(lambda ev: ev.get("event") == "ready" or ev.get("event") == "error",
                                    START_TIMEOUT_S, "start")
        if self.ready.get("event") == "error":
            self._fail_from(self.ready, "start")
        if self.ready.get("protocol") != PROTOCOL:
            self._kill()
            raise RenderFailed("protocol", f"the renderer speaks protocol {self.ready.get('protocol')!r}, this "
                               f"service {PROTOCOL}: rebuild hairpt")
        if self.warm_up:
            self.warmed_up = self._call("warm_up", timeout_s=WARM_UP_TIMEOUT_S, what="warm-up")

    def _read_stdout(self, proc: subprocess.Popen, events: queue.Queue) -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            ev = parse_event(line)
            if ev is not None:
                events.put(ev)
            elif line.strip():
                self._note_stderr(line.strip() + "\n")   # not an event: kept with the diagnostics
        events.put(_EOF)

    def _read_stderr(self, proc: subprocess.Popen) -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            self._note_stderr(line)

    def _note_stderr(self, line: str) -> None:
        self._stderr.append(line)
        self._stderr_count += 1

    def _stderr_since(self, count: int) -> str:
        lines = list(self._stderr)
        new = min(len(lines), self._stderr_count - count)
        return "".join(lines[len(lines) - new:]) if new > 0 else ""

    def _kill(self) -> None:
        proc = self._proc
        if proc is None:
            return
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            pass

    def _discard(self) -> None:
        """Forget a dead (or killed) process."""
        if self._proc is not None:
            self._kill()
            for pipe in (self._proc.stdin, self._proc.stdout, self._proc.stderr):
                try:
                    if pipe is not None:
                        pipe.close()
                except OSError:
                    pass
        self._proc = None
        self.ready = None
        self.warmed_up = None

    def close(self, timeout_s: float = 5.0) -> None:
        """Shut the renderer down (a clean ``shutdown``, then SIGKILL if it does not go)."""
        with self._lock:
            proc = self._proc
            if proc is None:
                return
            if proc.poll() is None:
                try:
                    self._send({"op": "shutdown", "id": "shutdown"})
                    proc.wait(timeout_s)
                except (OSError, subprocess.TimeoutExpired):
                    pass
            self._discard()

    def __enter__(self) -> RendererSession:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------------------------------ requests
    def _send(self, request: dict[str, Any]) -> None:
        proc = self._proc
        if proc is None or proc.stdin is None:
            raise BrokenPipeError("no renderer")
        proc.stdin.write(json.dumps(request) + "\n")
        proc.stdin.flush()

    def _dead(self, what: str, since: float) -> RenderFailed:
        """The process ended while ``what`` waited for it: the failure, typed as run_hairpt types it."""
        proc = self._proc
        rc = proc.wait() if proc is not None else None
        secs = time.monotonic() - since
        stderr = "".join(self._stderr)
        self._discard()
        return exit_failure(rc, secs, stderr, during=what)

    def _fail_from(self, ev: dict[str, Any], what: str) -> None:
        kind = str(ev.get("kind", ""))
        message = str(ev.get("message", ""))
        if kind not in RENDERER_KINDS and kind != "canceled":
            kind, message = "protocol", f"{what}: {kind or 'untyped'} error: {message}"
        raise RenderFailed(kind, message, exit_code=None, stderr=self._stderr_since(0))

    def _wait_for(self, match: Callable[[dict], bool], timeout_s: float, what: str) -> dict[str, Any]:
        since = time.monotonic()
        deadline = since + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                self._discard()
                raise RenderFailed("timeout", f"the renderer did not answer {what} within {timeout_s:g} s")
            try:
                ev = self._events.get(timeout=min(left, 0.5))
            except queue.Empty:
                continue
            if ev is _EOF:
                raise self._dead(what, since)
            if match(ev):
                return ev

    def _call(self, op: str, *, timeout_s: float = REPLY_TIMEOUT_S, what: str | None = None) -> dict[str, Any]:
        rid = f"{op}-{next(self._ids)}"
        try:
            self._send({"op": op, "id": rid})
        except OSError:
            raise self._dead(what or op, time.monotonic()) from None
        ev = self._wait_for(lambda e: e.get("id") == rid, timeout_s, what or op)
        if ev.get("event") == "error":
            self._fail_from(ev, what or op)
        return ev

    def stats(self) -> dict[str, Any]:
        """The renderer's scene cache, resident set and device bytes now (starts it if needed)."""
        with self._lock:
            self.start()
            return self._call("stats")

    def clear_cache(self) -> None:
        with self._lock:
            if self.alive:
                self._call("clear_cache")

    def render(self, scene: str | Path, out: str | Path, *, on_progress: Callable[[Progress], None] | None = None,
               timeout_s: float | None = None, cancel: threading.Event | None = None,
               preview: str | Path | None = None,
               on_preview: Callable[[Preview], None] | None = None) -> HairptRun:
        """Render the prepared ``scene`` into ``out`` (render.exr, metrics.json), as ``hairpt render`` does.
        ``preview``: a file the renderer writes the frame so far to after its batches (``hairpt render --preview``),
        each announced to ``on_preview``. Raises RenderFailed (hairpt's kinds, or signal / timeout / canceled /
        protocol)."""
        with self._lock:
            t0 = time.monotonic()
            if cancel is not None and cancel.is_set():
                raise RenderFailed("canceled", "renderer stopped after 0.0 s: canceled", seconds=0.0)
            if not self.alive:
                self._spawn()
            rid = f"render-{next(self._ids)}"
            err_mark = self._stderr_count
            request = {"op": "render", "id": rid, "scene": str(scene), "out": str(out)}
            if preview is not None:
                request["preview"] = str(preview)
            try:
                self._send(request)
            except OSError:
                raise self._dead("a render", t0) from None
            try:
                return self._await_render(rid, t0, err_mark, on_progress, timeout_s, cancel, on_preview)
            except RenderFailed:
                raise
            except BaseException:   # the caller's callback raised, or an interrupt: stop the render with it
                self._discard()
                raise

    def _await_render(self, rid: str, t0: float, err_mark: int, on_progress: Callable[[Progress], None] | None,
                      timeout_s: float | None, cancel: threading.Event | None,
                      on_preview: Callable[[Preview], None] | None = None) -> HairptRun:
        """The events of render ``rid`` until it ends (the rules of ``render``)."""
        events: list[dict] = []
        stopped: str | None = None
        kill_at: float | None = None
        deadline = None if timeout_s is None else t0 + timeout_s
        while True:
            now = time.monotonic()
            if stopped is None:
                if cancel is not None and cancel.is_set():
                    stopped = "canceled"
                elif deadline is not None and now >= deadline:
                    stopped = "timeout"
                if stopped is not None:
                    kill_at = now + CANCEL_GRACE_S
                    try:
                        self._send({"op": "cancel", "id": rid})
                    except OSError:
                        pass
            if kill_at is not None and now >= kill_at:
                self._discard()   # it did not stop in time: the next render starts a new process
                raise self._stopped(stopped, timeout_s, t0, self._stderr_since(err_mark))
            try:
                ev = self._events.get(timeout=0.05)
            except queue.Empty:
                continue
            if ev is _EOF:
                if stopped is not None:
                    self._discard()
                    raise self._stopped(stopped, timeout_s, t0, self._stderr_since(err_mark))
                raise self._dead("a render", t0)
            if ev.get("id") != rid:
                continue
            events.append(ev)
            kind = ev.get("event")
            if kind in ("progress", "preview"):
                if stopped is None:
                    notify(ev, on_progress, on_preview)
            elif kind == "done":
                if stopped is not None:
                    raise self._stopped(stopped, timeout_s, t0, self._stderr_since(err_mark))
                stderr = self._stderr_since(err_mark)
                if ev.get("warning"):
                    stderr += f"hairpt: warning: {ev['warning']}\n"
                return HairptRun(done=ev, events=events, stderr=stderr, seconds=time.monotonic() - t0)
            elif kind == "error":
                if ev.get("kind") == "canceled" or stopped is not None:
                    raise self._stopped(stopped or "canceled", timeout_s, t0, self._stderr_since(err_mark))
                err_kind = str(ev.get("kind"))
                if err_kind not in RENDERER_KINDS:
                    err_kind = "protocol"
                raise RenderFailed(err_kind, str(ev.get("message", "")), exit_code=None,
                                   seconds=time.monotonic() - t0, stderr=self._stderr_since(err_mark))

    @staticmethod
    def _stopped(reason: str | None, timeout_s: float | None, t0: float, stderr: str) -> RenderFailed:
        secs = time.monotonic() - t0
        what = f"time limit of {timeout_s:g} s" if reason == "timeout" else "canceled"
        return RenderFailed(reason or "canceled", f"renderer stopped after {secs:.1f} s: {what}", seconds=secs,
                            stderr=stderr)


__all__ = ["RendererSession"]
