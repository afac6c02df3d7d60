"""The distributed queue: Celery with a Redis broker, one queue per capability.

The database stays the source of truth and private to the API. A Celery message carries nothing but a job id;
whoever receives it asks the API to claim that job (``POST /v1/internal/jobs/{id}/claim``), and the store lets
exactly one claimer have a queued job, so a duplicate or late message is dropped at once. Hence:

* routing: a job that requires a capability goes to the queue ``hairlook.<capability>`` (``native_lss``,
  ``gpu``, ``lavapipe``, ``nvidia``, ``cpu`` ...); a job that accepts any device goes to ``hairlook.any``, which
  every worker consumes, so the first free worker takes it;
* ``acks_late`` with ``task_reject_on_worker_lost``: a message is acknowledged only after its attempt ended,
  and a render process that dies has its message put back; prefetch 1: a busy worker holds no other message;
* the broker's visibility timeout is above the longest allowed render, so Redis does not hand a running job's
  message to a second worker (if it did, the claim would be refused);
* a lost message (a broker restarted without persistence) is sent again by the API's dispatcher
  (hairlook.worker.dispatch) once ``redispatch_s`` has passed; a job that goes back to queued (its worker died,
  a transient failure, a retry) is sent again at once.

Job priority becomes one of Redis' ten priority levels (0 first): higher job priorities map to lower levels.
"""

from __future__ import annotations

from celery import Celery

from hairlook.config import Settings

TASK_NAME = "hairlook.render"
QUEUE_PREFIX = "hairlook."
ANY_QUEUE = QUEUE_PREFIX + "any"
PRIORITY_LEVELS = 10


def queue_for(requires: str | None) -> str:
    """The Celery queue of a job that requires ``requires`` (None: any device)."""
    return QUEUE_PREFIX + requires if requires else ANY_QUEUE


def queues_for(capabilities: set[str] | frozenset[str]) -> list[str]:
    """The queues a worker with ``capabilities`` consumes: every capability's queue and the any-device queue."""
    return [ANY_QUEUE, *(queue_for(c) for c in sorted(capabilities))]


def broker_priority(priority: int) -> int:
    """Job priority (higher first) -> a Redis priority level (0 first): 0 is level 5, each tenfold step of a
    positive (negative) priority one level up (down), clamped to 0..9."""
    if priority == 0:
        return 5
    steps = min(5, len(str(abs(priority))))
    return max(0, 5 - steps) if priority > 0 else min(PRIORITY_LEVELS - 1, 5 + steps)


def visibility_timeout_s(settings: Settings) -> float:
    """How long Redis waits for an unacknowledged message before handing it out again: the longest allowed
    render, plus leases and a margin."""
    return settings.max_time_limit_s + 3 * settings.lease_s + 600.0


def make_celery(settings: Settings) -> Celery:
    app = Celery("hairlook", broker=settings.broker_url, set_as_current=False)
    app.conf.update(
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        task_acks_on_failure_or_timeout=True,
        worker_prefetch_multiplier=1,
        task_ignore_result=True,
        task_serializer="json",
        accept_content=["json"],
        task_default_queue=ANY_QUEUE,
        task_create_missing_queues=True,
        broker_connection_retry_on_startup=True,
        broker_connection_timeout=5,
        task_publish_retry=True,
        task_publish_retry_policy={"max_retries": 2, "interval_start": 0.2, "interval_step": 0.5,
                                   "interval_max": 1.0},
        broker_transport_options={
            "visibility_timeout": visibility_timeout_s(settings),
            "queue_order_strategy": "priority",
            "priority_steps": list(range(PRIORITY_LEVELS)),
            "sep": ":",
        },
        worker_cancel_long_running_tasks_on_connection_loss=True,
        worker_hijack_root_logger=False,
        worker_send_task_events=False,
        task_send_sent_event=False,
    )
    return app
