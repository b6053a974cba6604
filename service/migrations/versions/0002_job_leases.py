"""Fleet mode (IMITATOR_QUEUE_URL): a lease per running job, its attempts, and the version it made.

* ``attempts``: how many times a worker has claimed the job (a job whose worker vanished is claimed again, up to
  IMITATOR_JOB_MAX_ATTEMPTS, then failed);
* ``lease_owner`` / ``lease_expires``: the worker running the job and until when (epoch seconds) its claim holds;
  the worker renews it while the job runs, so an expired lease means the worker is gone;
* ``started_at``: when the current attempt started (epoch seconds), for the job timeout;
* ``enqueued_at``: when the job's message last reached the broker (NULL: never; it is sent again);
* ``version``: the profile version the job made; a job completes once, so it makes at most one.

Revision ID: 0002
Revises: 0001
"""

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None

REAL: sa.types.TypeEngine[float] = sa.Double().with_variant(sa.REAL(), "sqlite")


def columns() -> list[sa.Column]:
    return [
        sa.Column("attempts", sa.Integer, nullable=False, server_default=sa.text("0")),
        sa.Column("lease_owner", sa.Text),
        sa.Column("lease_expires", REAL),
        sa.Column("started_at", REAL),
        sa.Column("enqueued_at", REAL),
        sa.Column("version", sa.Integer),
    ]


def upgrade() -> None:
    for column in columns():
        op.add_column("jobs", column)


def downgrade() -> None:
    with op.batch_alter_table("jobs") as batch:
        for column in reversed(columns()):
            batch.drop_column(column.name)
