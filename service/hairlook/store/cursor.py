"""Opaque keyset cursors: a page ends at a (created_at, id) position and the next page starts strictly after it.

The cursor is URL-safe base64 (no padding) of the JSON ``["<created_at ISO-8601 UTC>", "<id>"]``. Because the
position is a row's own sort key and not an offset, rows inserted or changed between pages neither repeat nor
shift the rest: the listing order (created_at DESC, id DESC) is total and a row's created_at never changes.
"""

from __future__ import annotations

import base64
import binascii
import json
from datetime import UTC, datetime

from sqlalchemy import and_, or_

from hairlook.store.columns import bound_time
from hairlook.store.errors import InvalidCursor

MAX_CURSOR_CHARS = 512


def encode_cursor(created_at: datetime, ident: str) -> str:
    raw = json.dumps([created_at.astimezone(UTC).isoformat(), ident], separators=(",", ":"))
    return base64.urlsafe_b64encode(raw.encode()).decode().rstrip("=")


def decode_cursor(cursor: str) -> tuple[datetime, str]:
    if not isinstance(cursor, str) or not cursor or len(cursor) > MAX_CURSOR_CHARS:
        raise InvalidCursor(str(cursor))
    try:
        raw = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4))
        stamp, ident = json.loads(raw)
        created_at = datetime.fromisoformat(stamp)
    except (binascii.Error, ValueError, TypeError, UnicodeDecodeError) as e:
        raise InvalidCursor(cursor) from e
    if not isinstance(ident, str) or not ident or created_at.tzinfo is None:
        raise InvalidCursor(cursor)
    try:   # 0001-01-01T00:00:00+23:59 parses, but lies before the first representable UTC instant
        return created_at.astimezone(UTC), ident
    except (OverflowError, ValueError) as e:
        raise InvalidCursor(cursor) from e


def keyset_after(created_col, id_col, cursor: str | None):
    """The WHERE clause of the rows strictly after ``cursor`` in (created_at DESC, id DESC) order; None for
    the first page."""
    if cursor is None:
        return None
    created_at, ident = decode_cursor(cursor)
    return or_(created_col < bound_time(created_at),
               and_(created_col == bound_time(created_at), id_col < ident))
