"""Prometheus metrics of one app (its own registry): jobs by state and workers (read at scrape time from the
store and the pool), and a histogram of render seconds by outcome (fed by the worker pool)."""

from __future__ import annotations

import logging

from prometheus_client import CollectorRegistry, Histogram
from prometheus_client.core import GaugeMetricFamily

from hairlook.store import JobRecord, JobStatus

log = logging.getLogger("hairlook.api")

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
        workers = GaugeMetricFamily("hairlook_workers", "embedded workers by activity", labels=["activity"])
        pool = self.service.pool
        snap = pool.snapshot() if pool is not None else []
        busy = sum(1 for w in snap if w["current_job"])
        workers.add_metric(["busy"], busy)
        workers.add_metric(["idle"], len(snap) - busy)
        yield workers


class ServiceMetrics:
    def __init__(self, service):
        self.registry = CollectorRegistry()
        self.render_seconds = Histogram("hairlook_render_seconds", "wall seconds of one render attempt, by outcome",
                                        ["outcome"], buckets=RENDER_BUCKETS, registry=self.registry)
        self.registry.register(_StateCollector(service))

    def observe(self, job: JobRecord, status: JobStatus | None, seconds: float) -> None:
        self.render_seconds.labels(outcome=status.value if status is not None else "lease_lost").observe(seconds)
