"""Benchmark results of the CI performance dashboard (bench_runs, bench_results) and the quality setting a
job's time budget chose (job_budgets).

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-17
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def _ts(name: str, nullable: bool) -> sa.Column:
    return sa.Column(name, sa.DateTime(timezone=True), nullable=nullable)


def upgrade() -> None:
    op.create_table(
        "bench_runs",
        sa.Column("id", sa.String(32), nullable=False),
        _ts("time", False),
        _ts("received_at", False),
        sa.Column("commit", sa.String(64), nullable=False),
        sa.Column("branch", sa.String(255), nullable=False),
        sa.Column("device", sa.String(255), nullable=False),
        sa.Column("device_class", sa.String(64), nullable=False),
        sa.Column("has_table", sa.Boolean(), nullable=False),
        sa.Column("has_trade", sa.Boolean(), nullable=False),
        sa.Column("settings", sa.JSON(), nullable=True),
        sa.Column("meta", sa.JSON(), nullable=True),
        sa.PrimaryKeyConstraint("id", name="pk_bench_runs"),
    )
    op.create_index("ix_bench_runs_time_id", "bench_runs", ["time", "id"])
    op.create_index("ix_bench_runs_device_branch_time", "bench_runs", ["device", "branch", "time"])
    op.create_index("ix_bench_runs_device_class_has_trade_time", "bench_runs",
                    ["device_class", "has_trade", "time"])

    op.create_table(
        "bench_results",
        sa.Column("run_id", sa.String(32), nullable=False),
        sa.Column("benchmark", sa.String(255), nullable=False),
        sa.Column("measure", sa.String(255), nullable=False),
        sa.Column("value", sa.Double(), nullable=False),
        sa.Column("lower_value", sa.Double(), nullable=True),
        sa.Column("upper_value", sa.Double(), nullable=True),
        sa.PrimaryKeyConstraint("run_id", "benchmark", "measure", name="pk_bench_results"),
        sa.ForeignKeyConstraint(["run_id"], ["bench_runs.id"], name="fk_bench_results_run_id_bench_runs",
                                ondelete="CASCADE"),
    )
    op.create_index("ix_bench_results_benchmark_measure", "bench_results", ["benchmark", "measure"])

    op.create_table(
        "job_budgets",
        sa.Column("job_id", sa.String(32), nullable=False),
        sa.Column("budget_ms", sa.Double(), nullable=False),
        sa.Column("device_class", sa.String(64), nullable=False),
        sa.Column("trade_run", sa.String(32), nullable=False),
        sa.Column("chosen", sa.String(255), nullable=False),
        sa.Column("settings", sa.JSON(), nullable=False),
        sa.Column("predicted_ms", sa.Double(), nullable=False),
        sa.Column("predicted_error", sa.Double(), nullable=False),
        _ts("created_at", False),
        sa.PrimaryKeyConstraint("job_id", name="pk_job_budgets"),
        sa.ForeignKeyConstraint(["job_id"], ["jobs.id"], name="fk_job_budgets_job_id_jobs", ondelete="CASCADE"),
        sa.ForeignKeyConstraint(["trade_run"], ["bench_runs.id"], name="fk_job_budgets_trade_run_bench_runs"),
    )


def downgrade() -> None:
    op.drop_table("job_budgets")
    op.drop_index("ix_bench_results_benchmark_measure", table_name="bench_results")
    op.drop_table("bench_results")
    op.drop_index("ix_bench_runs_device_class_has_trade_time", table_name="bench_runs")
    op.drop_index("ix_bench_runs_device_branch_time", table_name="bench_runs")
    op.drop_index("ix_bench_runs_time_id", table_name="bench_runs")
    op.drop_table("bench_runs")
