"""``Store``: the job store's one entry point (open it with hairlook.store.open_store(url))."""

from __future__ import annotations

from collections.abc import Callable
from datetime import UTC, datetime

from sqlalchemy.engine import Engine

from hairlook.store.benchmarks import BenchmarkOps
from hairlook.store.catalog import CatalogOps
from hairlook.store.jobs import JobOps


def system_clock() -> datetime:
    return datetime.now(UTC)


class Store(JobOps, CatalogOps, BenchmarkOps):
    """Jobs (JobOps), batches, assets and workers (CatalogOps), benchmark runs and job budgets (BenchmarkOps)
    in one SQL database.

    Thread-safe: each call takes a pooled connection for its own short transaction and returns plain records
    (hairlook.store.records), so one Store serves every thread of a process. Build it with ``open_store``.
    """

    def __init__(self, engine: Engine, *, clock: Callable[[], datetime] | None = None):
        self._engine = engine
        self._clock = clock or system_clock

    @property
    def engine(self) -> Engine:
        return self._engine

    @property
    def backend(self) -> str:
        """"sqlite" or "postgresql"."""
        return self._engine.dialect.name

    @property
    def url(self) -> str:
        """The database URL, password hidden."""
        return self._engine.url.render_as_string(hide_password=True)

    def close(self) -> None:
        """Close the pooled connections (the Store is not used afterwards)."""
        self._engine.dispose()

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Store({self.url!r})"
