"""jobs.reuse_key (the content hash of what can change a pixel, hairlook.worker.reuse) and jobs.reused_from (the
job whose result a reused job answers with).

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-23
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("jobs") as batch:
        batch.add_column(sa.Column("reuse_key", sa.String(64), nullable=True))
        batch.add_column(sa.Column("reused_from", sa.String(32), nullable=True))
    op.create_index("ix_jobs_reuse_key_status", "jobs", ["reuse_key", "status"])


def downgrade() -> None:
    op.drop_index("ix_jobs_reuse_key_status", table_name="jobs")
    with op.batch_alter_table("jobs") as batch:
        batch.drop_column("reused_from")
        batch.drop_column("reuse_key")
