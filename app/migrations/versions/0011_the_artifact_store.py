"""the artifact store: the files every API replica and worker reads (checkpoints, banks, probe files, a
traversal's state, built pools), keyed by their path relative to the artifact directory, with sha256 and bytes

Rows stored before keep their absolute paths, which name files on the machine that wrote them; they are read
from there as before (app.store.fetch). The downgrade drops the table: the files stay where they were written.

Revision ID: 0011
Revises: 0010
Create Date: 2026-12-21 22:45:00
"""

from alembic import op
import sqlalchemy as sa
import sqlmodel.sql.sqltypes  # binds sqlmodel; the explicit submodule lets mypy see sqlmodel.sql


revision = '0011'
down_revision = '0010'
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        'artifact',
        sa.Column('key', sqlmodel.sql.sqltypes.AutoString(length=300), nullable=False),
        sa.Column('sha256', sqlmodel.sql.sqltypes.AutoString(length=64), nullable=False),
        sa.Column('size', sa.BigInteger(), nullable=False),
        sa.Column('data', sa.LargeBinary(), nullable=False),
        sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint('key'),
    )


def downgrade() -> None:
    op.drop_table('artifact')
