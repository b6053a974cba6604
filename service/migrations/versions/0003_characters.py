"""The user's own characters (POST /v1/characters): one row per uploaded GLB, its blob and what drives it.

* ``blob_key``: the GLB in the blob store (``characters/<id>.glb``);
* ``info``: JSON of runtime.character.CharacterInfo.summary() (targets, driven, unmatched, head node, vertices).

Revision ID: 0003
Revises: 0002
"""

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "characters",
        sa.Column("id", sa.Text, primary_key=True),
        sa.Column("owner", sa.Text, nullable=False),
        sa.Column("name", sa.Text, nullable=False),
        sa.Column("size_bytes", sa.Integer, nullable=False),
        sa.Column("blob_key", sa.Text, nullable=False),
        sa.Column("info", sa.Text, nullable=False),
        sa.Column("created_at", sa.Text, nullable=False),
    )
    op.create_index("characters_owner", "characters", ["owner", "created_at"])


def downgrade() -> None:
    op.drop_index("characters_owner", table_name="characters")
    op.drop_table("characters")
