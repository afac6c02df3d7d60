"""The API side of the distributed queue (HAIRLOOK_QUEUE=celery): a thread in ``hairlook serve`` that sends
every queued job to its Celery queue and puts the jobs of dead workers back.

Each round (every DISPATCH_POLL_S, or at once when a route calls ``wake``): ``requeue_expired`` (a distributed
worker that stopped heartbeating loses its job, exactly as an embedded one does), then every queued job without
a live message is sent and marked: never sent since it was queued, sent more than ``redispatch_s`` ago, or
waiting while a worker of its queue has sat idle for LOST_AFTER_S (the message died with a killed worker).
A broker that does not answer is logged and tried again next round; the jobs stay queued in the database.
The outcomes that distributed workers report through the API reach the same hooks as the embedded pool's
(``report``: batch contact sheets, metrics).
"""

from __future__ import annotations

import logging
import threading
import uuid
from datetime import UTC, datetime, timedelta
from typing import Any

from hairlook.config import Settings
from hairlook.store import JobRecord, Store
from hairlook.worker.attempt import OutcomeHooks
from hairlook.worker.batches import BatchSheetHook
from hairlook.worker.distributed import TASK_NAME, broker_priority, make_celery, queue_for

log = logging.getLogger("hairlook.dispatch")

DISPATCH_POLL_S = 1.0
BROKER_RETRY_S = 5.0
LOST_AFTER_S = 10.0       # a serving worker idle this long while a message waits: the message is lost
WORKER_SEEN_S = 30.0      # a worker heartbeats every 10 s while idle


class CeleryDispatcher(OutcomeHooks):
    """Sends queued jobs to Celery; the reaper of distributed workers' leases. Offers the worker pool's
    interface to the routes (wake, report, on_outcome, snapshot; it has no local workers)."""

    def __init__(self, store: Store, settings: Settings, celery_app: Any = None):
        self.store, self.settings = store, settings
        self.app = celery_app or make_celery(settings)
        self.workers: list[Any] = []
        self.stopping = threading.Event()
        self._work = threading.Event()
        self._hooks = [BatchSheetHook(store, settings)]
        self._thread = threading.Thread(target=self._loop, name="dispatcher", daemon=True)
        self.sent = 0
        self.broker_ok: bool | None = None

    # ---- the worker pool's interface
    def snapshot(self) -> list[dict[str, Any]]:
        return []

    def wake(self) -> None:
        self._work.set()

    def start(self) -> None:
        self._thread.start()
        log.info("dispatching queued jobs to Celery at %s", _redacted(self.settings.broker_url))

    def stop(self, timeout: float = 5.0) -> None:
        self.stopping.set()
        self._work.set()
        self._thread.join(timeout)

    # ---- the loop
    def _loop(self) -> None:
        reap_every = max(0.5, min(5.0, self.settings.lease_s / 3.0))
        last_reap = 0.0
        while not self.stopping.is_set():
            if self._work.wait(DISPATCH_POLL_S):
                self._work.clear()
            if self.stopping.is_set():
                return
            now = datetime.now(UTC).timestamp()
            if now - last_reap >= reap_every:
                last_reap = now
                try:
                    self.store.requeue_expired()
                except Exception:
                    log.exception("dispatcher: requeue_expired failed")
            try:
                self.dispatch_once()
            except Exception:
                log.exception("dispatcher: round failed")
                self.stopping.wait(BROKER_RETRY_S)

    def _lost(self, now: datetime) -> list[JobRecord]:
        """Queued jobs whose message must be lost although redispatch_s has not passed: a worker consuming the
        job's queue has been idle for LOST_AFTER_S while the message was waiting (a live message would have
        reached it within a moment). Covers the message a worker held when it was killed: with acks_late it
        stays with the dead worker until the broker's visibility timeout."""
        idle = self.store.idle_queues(seen_since=now - timedelta(seconds=WORKER_SEEN_S),
                                      idle_since=now - timedelta(seconds=LOST_AFTER_S))
        if not idle:
            return []
        waiting = self.store.undispatched(now - timedelta(seconds=LOST_AFTER_S), limit=200)
        return [j for j in waiting if queue_for(j.requires) in idle]

    def dispatch_once(self) -> int:
        """Send every queued job without a live message; returns how many were sent."""
        now = datetime.now(UTC)
        stale = now - timedelta(seconds=self.settings.redispatch_s)
        sent = 0
        lost = self._lost(now)
        if lost:
            log.warning("%d queued job(s) waited while a worker of their queue was idle: their messages are "
                        "lost; sending them again", len(lost))
        while True:
            jobs = lost or self.store.undispatched(stale, limit=200)
            lost = []
            if not jobs:
                break
            for job in jobs:
                try:
                    self.app.send_task(TASK_NAME, args=[job.id], queue=queue_for(job.requires),
                                       priority=broker_priority(job.priority),
                                       task_id=f"{job.id}-{job.attempts}-{uuid.uuid4().hex[:8]}")
                except Exception as e:
                    if self.broker_ok is not False:
                        log.error("the broker does not take messages (%s: %s); the jobs stay queued",
                                  type(e).__name__, e)
                    self.broker_ok = False
                    raise
                self.broker_ok = True
                self.store.mark_dispatched(job.id)
                sent += 1
            if len(jobs) < 200:
                break
        self.sent += sent
        return sent


def _redacted(url: str) -> str:
    """A broker URL without its password, for logs."""
    head, sep, tail = url.rpartition("@")
    if not sep:
        return url
    scheme, _, creds = head.partition("://")
    user = creds.split(":", 1)[0]
    return f"{scheme}://{user}:***@{tail}"
