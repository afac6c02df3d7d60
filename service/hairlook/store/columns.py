"""Column types that behave the same on SQLite and PostgreSQL."""

from __future__ import annotations

from datetime import UTC, datetime

from sqlalchemy import DateTime, String, literal
from sqlalchemy.types import TypeDecorator

from hairlook.store.status import JobStatus


class UTCDateTime(TypeDecorator):
    """A point in time, always timezone-aware UTC in Python.

    PostgreSQL stores ``timestamp with time zone``. SQLite has no such type: the value is stored as naive UTC
    text in SQLAlchemy's fixed-width format (microseconds always written), so comparing two stored values, or a
    stored value with a bound one, in SQL orders them in time. Naive datetimes are refused on the way in.
    """

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value, dialect):
        if value is None:
            return None
        if not isinstance(value, datetime):
            raise TypeError(f"expected a datetime, got {type(value).__name__}")
        if value.tzinfo is None or value.utcoffset() is None:
            raise ValueError(f"naive datetime {value.isoformat()}: the store needs timezone-aware times")
        value = value.astimezone(UTC)
        if dialect.name == "sqlite":
            value = value.replace(tzinfo=None)
        return value

    def process_result_value(self, value, dialect):
        if value is None:
            return None
        if value.tzinfo is None:
            return value.replace(tzinfo=UTC)
        return value.astimezone(UTC)


class StatusType(TypeDecorator):
    """JobStatus stored as its string value (VARCHAR(16); the table's CHECK constraint lists the values)."""

    impl = String(16)
    cache_ok = True

    def process_bind_param(self, value, dialect):
        if value is None:
            return None
        return JobStatus(value).value

    def process_result_value(self, value, dialect):
        if value is None:
            return None
        return JobStatus(value)


def bound_time(value: datetime):
    """``value`` as a bound parameter of the UTCDateTime type (for CASE branches and comparisons that have no
    column to take the type from)."""
    return literal(value, UTCDateTime())
