"""How a renderer run fails, typed: a caller (the CLI's exit code, a worker's retry policy) decides on ``kind``.

hairpt reports its own failures as one JSON line ``{"event": "error", "kind": ..., "message": ...}`` with a
distinct exit code (docs/RENDERER.md has the table); ``RenderFailed.kind`` is that kind, or one of the kinds
this side adds when hairpt could not say: ``signal`` (killed or crashed by a signal), ``timeout`` (the time
limit ran out), ``canceled`` (the caller canceled; spelled as the job status JobStatus.canceled), ``protocol`` (it exited non-zero without an error line,
or succeeded without a done line).
"""

from __future__ import annotations

import signal as _signal

# hairpt's kinds (renderer_cpp/src/errors.h) and the ones added here. A worker may retry the transient ones. A
# timeout is final: the same job under the same limit runs out of time again (retrying it only holds a worker for
# max_attempts times the limit).
RENDERER_KINDS = ("usage", "bad_scene", "no_device", "device_lost", "out_of_memory", "internal")
LOCAL_KINDS = ("signal", "timeout", "canceled", "protocol")
TRANSIENT_KINDS = frozenset({"device_lost", "signal"})


class RendererNotFound(RuntimeError):
    """No hairpt binary to run (the CLI exits with 127)."""


def signal_name(signum: int) -> str:
    try:
        return _signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


class RenderFailed(RuntimeError):
    """A hairpt run failed. ``kind`` is one of RENDERER_KINDS or LOCAL_KINDS; ``exit_code`` is the process's
    (negative: the signal number, as subprocess reports it); ``stderr`` its last output."""

    def __init__(self, kind: str, message: str, *, exit_code: int | None = None, seconds: float | None = None,
                 stderr: str = ""):
        super().__init__(message)
        self.kind = kind
        self.message = message
        self.exit_code = exit_code
        self.seconds = seconds
        self.stderr = stderr

    @property
    def transient(self) -> bool:
        """Worth retrying on the same or another worker (the scene itself is not at fault)."""
        return self.kind in TRANSIENT_KINDS

    def __str__(self) -> str:
        return self.message
