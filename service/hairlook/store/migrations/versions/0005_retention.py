"""An index on jobs (finished_at, id): the retention policy (hairlook.worker.retention) reads the finished jobs
oldest finished first, and those finished before a time.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-24
"""

from __future__ import annotations

from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_index("ix_jobs_finished_at_id", "jobs", ["finished_at", "id"])


def downgrade() -> None:
    op.drop_index("ix_jobs_finished_at_id", table_name="jobs")
