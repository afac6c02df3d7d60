"""What the store refuses, typed, so a caller maps each to its answer (the REST API: 404, 409, 400).

Every message is one line that names the thing refused and why.
"""

from __future__ import annotations


class StoreError(Exception):
    """Base of every error the store raises on purpose."""


class NotFound(StoreError, LookupError):
    """No job, batch, asset or worker with that id (REST: 404)."""

    def __init__(self, what: str, ident: str):
        super().__init__(f"{what} {ident!r} not found")
        self.what = what
        self.ident = ident


class InvalidTransition(StoreError):
    """A status change the transition table (hairlook.store.status.TRANSITIONS) does not allow (REST: 409).

    ``old`` and ``new`` are the JobStatus values; ``job_id`` is set when a store call on a job was refused.
    """

    def __init__(self, old, new, message: str, *, job_id: str | None = None):
        super().__init__(message)
        self.old = old
        self.new = new
        self.job_id = job_id
        self.message = message


class IdempotencyConflict(StoreError):
    """An Idempotency-Key reused for a different submission (REST: 409 or 422)."""

    def __init__(self, key: str, job_id: str, fields: list[str]):
        super().__init__(f"Idempotency-Key {key!r} was first used for job {job_id} with a different submission "
                         f"(differs in: {', '.join(fields)})")
        self.key = key
        self.job_id = job_id
        self.fields = fields


class InvalidArgument(StoreError, ValueError, TypeError):
    """An argument of a store method out of its range or of the wrong type (REST: 422). One line naming the
    argument and the value. A ValueError and a TypeError both, so callers that catch either keep working."""


class InvalidCursor(StoreError, ValueError):
    """A pagination cursor this store did not hand out (REST: 400)."""

    def __init__(self, cursor: str):
        shown = cursor if len(cursor) <= 80 else cursor[:77] + "..."
        super().__init__(f"invalid cursor {shown!r}: pass back the next_cursor of the previous page unchanged")
        self.cursor = cursor
