"""Argument checks of the store's public methods: each failure is one InvalidArgument line (a ValueError and a
TypeError) that names the argument and the value."""

from __future__ import annotations

import json
import math
import re
from collections.abc import Iterable
from datetime import datetime
from typing import Any

from hairlook.store.db import json_dumps
from hairlook.store.errors import InvalidArgument
from hairlook.store.status import JobStatus

MAX_ID_CHARS = 255
MAX_PAGE = 1000


def canonical(value: Any) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=False)


def json_value(name: str, value: Any) -> Any:
    try:
        return json.loads(json_dumps(value))
    except (TypeError, ValueError) as e:
        raise InvalidArgument(f"{name}: not strict JSON ({e})") from None


def int_arg(name: str, value: Any, lo: int | None = None, hi: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise InvalidArgument(f"{name} must be an int, got {value!r}")
    if lo is not None and value < lo:
        raise InvalidArgument(f"{name} must be >= {lo}, got {value}")
    if hi is not None and value > hi:
        raise InvalidArgument(f"{name} must be <= {hi}, got {value}")
    return value


def seconds_arg(name: str, value: Any, *, optional: bool = False) -> float | None:
    if value is None and optional:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InvalidArgument(f"{name} must be a number of seconds, got {value!r}")
    value = float(value)
    if not math.isfinite(value) or value <= 0:
        raise InvalidArgument(f"{name} must be a finite number of seconds > 0, got {value}")
    return value


def time_arg(name: str, value: Any, *, optional: bool = False) -> datetime | None:
    """A timezone-aware datetime (or None when ``optional``)."""
    if value is None and optional:
        return None
    if not isinstance(value, datetime):
        raise InvalidArgument(f"{name} must be a timezone-aware datetime, got {value!r}")
    if value.tzinfo is None or value.utcoffset() is None:
        raise InvalidArgument(f"{name} must be a timezone-aware datetime, got the naive {value.isoformat()}")
    return value


def ids_arg(name: str, values: Any, *, limit: int = 64) -> list[str]:
    """A collection of ids (not one string), each a text_arg, duplicates dropped, at most MAX_PAGE."""
    if isinstance(values, str | bytes) or not isinstance(values, Iterable):
        raise InvalidArgument(f"{name} must be a collection of ids, got {values!r}")
    ids = list(dict.fromkeys(text_arg(f"{name} item", v, limit=limit) for v in values))
    if len(ids) > MAX_PAGE:
        raise InvalidArgument(f"{name}: at most {MAX_PAGE} ids per call, got {len(ids)}")
    return ids


def text_arg(name: str, value: Any, *, limit: int = MAX_ID_CHARS, optional: bool = False) -> str | None:
    if value is None and optional:
        return None
    if not isinstance(value, str) or not value or len(value) > limit:
        raise InvalidArgument(f"{name} must be a non-empty string of at most {limit} characters, got {value!r}")
    if any(ord(ch) < 32 for ch in value):
        raise InvalidArgument(f"{name} must not contain control characters, got {value!r}")
    return value


_REUSE_KEY = re.compile(r"[0-9a-f]{64}")


def reuse_key_arg(value: Any) -> str | None:
    """A reuse key (hairlook.worker.reuse): 64 lowercase hex digits (a SHA-256), or None."""
    if value is None:
        return None
    if not isinstance(value, str) or not _REUSE_KEY.fullmatch(value):
        raise InvalidArgument(f"reuse_key must be 64 lowercase hex digits (a SHA-256), got {value!r}")
    return value


def tags_arg(tags: Iterable[str]) -> list[str]:
    if isinstance(tags, str):
        raise InvalidArgument(f"tags must be a list of strings, not the string {tags!r}")
    out: list[str] = []
    for t in tags:
        text_arg("tag", t, limit=128)
        if t not in out:
            out.append(t)
    return out


def progress_arg(value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not 0.0 <= float(value) <= 1.0:
        raise InvalidArgument(f"progress must be a number in [0, 1], got {value!r}")
    return float(value)


def status_arg(value: JobStatus | str) -> JobStatus:
    try:
        return JobStatus(value)
    except ValueError:
        names = ", ".join(s.value for s in JobStatus)
        raise InvalidArgument(f"unknown job status {value!r}: one of {names}") from None


def page_size(limit: Any) -> int:
    int_arg("limit", limit, 1)
    if limit > MAX_PAGE:
        raise InvalidArgument(f"limit must be at most {MAX_PAGE}, got {limit}")
    return limit
