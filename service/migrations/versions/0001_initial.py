"""The schema of the releases before migrations (the SQLite store's _SCHEMA and _ADDED_COLUMNS).

Databases those releases made have no alembic_version table, so this revision runs on them too: it creates only
what is missing (every table, column and index is checked first), which upgrades them in place (the columns added
after a table first shipped: animations.info, jobs.result, profiles.gain), and Alembic then stamps them at it.

Revision ID: 0001
Revises:
"""

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None

# A frozen copy: later revisions change the schema with ops of their own, never by editing these tables.
REAL: sa.types.TypeEngine[float] = sa.Double().with_variant(sa.REAL(), "sqlite")
_meta = sa.MetaData()
_profiles = sa.Table(
    "profiles",
    _meta,
    sa.Column("id", sa.Text, primary_key=True),
    sa.Column("owner", sa.Text, nullable=False),
    sa.Column("name", sa.Text, nullable=False),
    sa.Column("status", sa.Text, nullable=False),
    sa.Column("version", sa.Integer, nullable=False, server_default=sa.text("0")),
    sa.Column("version_key", sa.Text),
    sa.Column("created_at", sa.Text, nullable=False),
    sa.Column("updated_at", sa.Text, nullable=False),
    sa.Column("gain", sa.Text),
    sa.Index("profiles_owner", "owner", "created_at"),
)
_jobs = sa.Table(
    "jobs",
    _meta,
    sa.Column("id", sa.Text, primary_key=True),
    sa.Column("owner", sa.Text, nullable=False),
    sa.Column("profile_id", sa.Text, nullable=False),
    sa.Column("kind", sa.Text, nullable=False),
    sa.Column("status", sa.Text, nullable=False),
    sa.Column("progress", REAL, nullable=False, server_default=sa.text("0")),
    sa.Column("stage", sa.Text, nullable=False, server_default="queued"),
    sa.Column("error", sa.Text),
    sa.Column("input_key", sa.Text, nullable=False),
    sa.Column("created_at", sa.Text, nullable=False),
    sa.Column("updated_at", sa.Text, nullable=False),
    sa.Column("result", sa.Text),
    sa.Index("jobs_status", "status", "created_at"),
)
_active = _jobs.c.status.in_(("queued", "running"))
sa.Index("jobs_one_active_per_profile", _jobs.c.profile_id, unique=True, sqlite_where=_active, postgresql_where=_active)
_animations = sa.Table(
    "animations",
    _meta,
    sa.Column("id", sa.Text, primary_key=True),
    sa.Column("owner", sa.Text, nullable=False),
    sa.Column("profile_id", sa.Text),
    sa.Column("profile_version", sa.Integer, nullable=False),
    sa.Column("format", sa.Text, nullable=False),
    sa.Column("frames", sa.Integer, nullable=False),
    sa.Column("fps", sa.Integer, nullable=False),
    sa.Column("duration_s", REAL, nullable=False),
    sa.Column("blob_key", sa.Text, nullable=False),
    sa.Column("created_at", sa.Text, nullable=False),
    sa.Column("info", sa.Text),
)


def upgrade() -> None:
    bind = op.get_bind()
    inspector = sa.inspect(bind)
    existing = set(inspector.get_table_names())
    for table in _meta.sorted_tables:
        if table.name not in existing:
            table.create(bind)  # with its indexes
            continue
        have = {c["name"] for c in inspector.get_columns(table.name)}
        for column in table.columns:
            if column.name not in have:  # only the nullable, default-less TEXT columns were ever added later
                op.add_column(table.name, sa.Column(column.name, column.type))
        for index in table.indexes:
            index.create(bind, checkfirst=True)


def downgrade() -> None:
    for table in reversed(_meta.sorted_tables):
        table.drop(op.get_bind())
