"""The job's states and THE transition table: the only place that says which status may follow which.

Every status change the store makes (hairlook.store.jobs) names its (old, new) pair and is checked against
``TRANSITIONS`` through ``check_transition``; a pair that is not in the table cannot be written. The states are
stored as their string values (a CHECK constraint in the initial migration lists them): adding a state needs a
migration as well as an entry here.
"""

from __future__ import annotations

from collections.abc import Mapping
from enum import StrEnum
from types import MappingProxyType

from hairlook.store.errors import InvalidTransition


class JobStatus(StrEnum):
    """A job's state (a str Enum: compares equal to and serialises as its value)."""

    queued = "queued"        # waiting for a worker; claimable when its `requires` capability is offered
    running = "running"      # claimed: a worker holds the lease (lease_owner, lease_expires_at) and heartbeats
    succeeded = "succeeded"  # final: the lease owner published result_dir; no other result can replace it
    failed = "failed"        # final until retried: a permanent error, or attempts used up (error, error_kind)
    canceled = "canceled"    # final until retried: canceled while queued, or the worker acknowledged a cancel


_S = JobStatus

# old status -> the statuses it may become. Why each edge exists:
#   queued  -> running    claim (attempts += 1)
#   queued  -> canceled   request_cancel of a job no worker holds
#   running -> succeeded  the lease owner's succeed()
#   running -> failed     permanent failure, attempts used up, or lease expired with no attempt left
#   running -> canceled   the lease owner acknowledges cancel_requested, or its lease expires after a cancel
#                         request, or it reports a transient failure after one
#   running -> queued     transient failure, or lease expired (worker lost), with attempts left
#   failed  -> queued     retry (attempts reset)
#   canceled -> queued    retry (attempts reset)
TRANSITIONS: Mapping[JobStatus, frozenset[JobStatus]] = MappingProxyType({
    _S.queued: frozenset({_S.running, _S.canceled}),
    _S.running: frozenset({_S.succeeded, _S.failed, _S.canceled, _S.queued}),
    _S.succeeded: frozenset(),
    _S.failed: frozenset({_S.queued}),
    _S.canceled: frozenset({_S.queued}),
})

# States no worker will touch again unless a client retries (succeeded: never).
FINAL_STATES = frozenset({_S.succeeded, _S.failed, _S.canceled})

# The statuses a client's retry acts on (running -> queued is the store's own edge: transient failure, lost
# lease). Each is a source of an edge to queued in TRANSITIONS.
RETRYABLE = frozenset({_S.failed, _S.canceled})
assert all(_S.queued in TRANSITIONS[s] for s in RETRYABLE)


def allowed_from(old: JobStatus) -> tuple[JobStatus, ...]:
    """The statuses ``old`` may become, in declaration order."""
    targets = TRANSITIONS[JobStatus(old)]
    return tuple(s for s in JobStatus if s in targets)


def transition_message(old: JobStatus, new: JobStatus) -> str:
    old, new = JobStatus(old), JobStatus(new)
    allowed = ", ".join(s.value for s in allowed_from(old)) or "none, it is final"
    return f"a {old.value} job cannot become {new.value} (allowed from {old.value}: {allowed})"


def retry_message(old: JobStatus) -> str:
    """Why a client's retry of a job in ``old`` (not failed or canceled) is refused."""
    old = JobStatus(old)
    return f"a {old.value} job cannot be retried (only failed or canceled jobs can)"


def check_transition(old: JobStatus | str, new: JobStatus | str, *, job_id: str | None = None) -> None:
    """Return if ``old -> new`` is in TRANSITIONS, else raise InvalidTransition with ``transition_message``.

    Staying in the same status is not a transition and is refused like any other pair not in the table.
    """
    old, new = JobStatus(old), JobStatus(new)
    if new not in TRANSITIONS[old]:
        raise InvalidTransition(old, new, transition_message(old, new), job_id=job_id)
