"""Prometheus metrics of one app (its own registry): jobs by state and workers (read at scrape time from the
store), histograms of render seconds by outcome and of queue wait (fed by the outcomes of every attempt,
embedded or distributed)."""

from __future__ import annotations

import logging
from datetime import UTC, datetime, timedelta

from prometheus_client import CollectorRegistry, Histogram
from prometheus_client.core import GaugeMetricFamily

from hairlook.store import JobRecord, JobStatus

log = logging.getLogger("hairlook.api")

WORKER_SEEN_S = 60.0     # a worker that heartbeats (idle every 10 s) counts as present
WAIT_BUCKETS = (0.01, 0.05, 0.1, 0.5, 1, 5, 10, 30, 60, 300, 1800, 3600, float("inf"))
RENDER_BUCKETS = (0.5, 1, 2, 5, 10, 30, 60, 120, 300, 600, 1800, 3600, float("inf"))


class _StateCollector:
    def __init__(self, service):
        self.service = service

    def describe(self):
        return []

    def collect(self):
        jobs = GaugeMetricFamily("hairlook_jobs", "jobs in the store by state", labels=["state"])
        store = self.service.store
        if store is not None:
            try:
                for status, n in store.counts().items():
                    jobs.add_metric([status.value], n)
            except Exception:
                log.exception("metrics: cannot count jobs")
        yield jobs
        workers = GaugeMetricFamily("hairlook_workers", "workers (embedded and distributed) that reported in the "
                                    f"last {WORKER_SEEN_S:g} s, by activity", labels=["activity"])
        seen = []
        if store is not None:
            try:
                seen = store.list_workers(seen_since=datetime.now(UTC) - timedelta(seconds=WORKER_SEEN_S))
            except Exception:
                log.exception("metrics: cannot list workers")
        busy = sum(1 for w in seen if w.current_job)
        workers.add_metric(["busy"], busy)
        workers.add_metric(["idle"], len(seen) - busy)
        yield workers


class ServiceMetrics:
    def __init__(self, service):
        self.registry = CollectorRegistry()
        self.render_seconds = Histogram("hairlook_render_seconds", "wall seconds of one render attempt, by outcome",
                                        ["outcome"], buckets=RENDER_BUCKETS, registry=self.registry)
        self.queue_wait = Histogram("hairlook_queue_wait_seconds", "seconds from submission to the start of the "
                                    "attempt that ended", buckets=WAIT_BUCKETS, registry=self.registry)
        self.registry.register(_StateCollector(service))

    def observe(self, job: JobRecord, status: JobStatus | None, seconds: float) -> None:
        self.render_seconds.labels(outcome=status.value if status is not None else "lease_lost").observe(seconds)
        if job.started_at is not None:
            self.queue_wait.observe(max(0.0, (job.started_at - job.created_at).total_seconds()))
