"""The transition table: every pair of statuses, allowed or refused with its exact message."""

from __future__ import annotations

import itertools

import pytest

from hairlook.store import TRANSITIONS, InvalidTransition, JobStatus, check_transition
from hairlook.store.status import FINAL_STATES, RETRYABLE, retry_message

# The table as the issue describes it, written out independently of the code.
EXPECTED = {
    "queued": {"running", "canceled"},
    "running": {"succeeded", "failed", "canceled", "queued"},
    "succeeded": set(),
    "failed": {"queued"},
    "canceled": {"queued"},
}
ALLOWED_TEXT = {
    "queued": "running, canceled",
    "running": "queued, succeeded, failed, canceled",
    "succeeded": "none, it is final",
    "failed": "queued",
    "canceled": "queued",
}


def test_states_and_values():
    assert [s.value for s in JobStatus] == ["queued", "running", "succeeded", "failed", "canceled"]
    assert JobStatus("running") is JobStatus.running and JobStatus.running == "running"
    assert isinstance(JobStatus.queued, str) and str(JobStatus.queued) == "queued"
    assert FINAL_STATES == {JobStatus.succeeded, JobStatus.failed, JobStatus.canceled}
    assert RETRYABLE == {JobStatus.failed, JobStatus.canceled}


def test_table_is_the_expected_one():
    assert {s.value: {t.value for t in targets} for s, targets in TRANSITIONS.items()} == EXPECTED
    with pytest.raises(TypeError):
        TRANSITIONS[JobStatus.succeeded] = frozenset({JobStatus.queued})  # read-only


@pytest.mark.parametrize("old,new", list(itertools.product(EXPECTED, EXPECTED)))
def test_every_pair(old, new):
    if new in EXPECTED[old]:
        check_transition(old, new)
        check_transition(JobStatus(old), JobStatus(new))
        return
    with pytest.raises(InvalidTransition) as ei:
        check_transition(old, new)
    assert str(ei.value) == f"a {old} job cannot become {new} (allowed from {old}: {ALLOWED_TEXT[old]})"
    assert ei.value.old is JobStatus(old) and ei.value.new is JobStatus(new) and ei.value.job_id is None


def test_exact_messages_spelled_out():
    with pytest.raises(InvalidTransition, match=r"^a succeeded job cannot become queued \(allowed from "
                                                r"succeeded: none, it is final\)$"):
        check_transition("succeeded", "queued")
    with pytest.raises(InvalidTransition) as ei:
        check_transition(JobStatus.queued, JobStatus.succeeded, job_id="abc")
    assert str(ei.value) == "a queued job cannot become succeeded (allowed from queued: running, canceled)"
    assert ei.value.job_id == "abc"
    assert retry_message("running") == "a running job cannot be retried (only failed or canceled jobs can)"


def test_unknown_status_is_a_value_error():
    with pytest.raises(ValueError):
        check_transition("queued", "paused")
