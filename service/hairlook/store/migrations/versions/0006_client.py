"""jobs.client: who submitted a job (the API's client namespace: a digest of the bearer token, or "public"), for
the quota of queued jobs per client (Settings.max_queued_jobs_per_client); an index on (client, status) counts a
client's queued jobs.

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-24
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("jobs") as batch:
        batch.add_column(sa.Column("client", sa.String(64), nullable=True))
    op.create_index("ix_jobs_client_status", "jobs", ["client", "status"])


def downgrade() -> None:
    op.drop_index("ix_jobs_client_status", table_name="jobs")
    with op.batch_alter_table("jobs") as batch:
        batch.drop_column("client")
