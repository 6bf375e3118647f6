"""held-out answers of a reward model

A reward model records how many decided held-out answers (not equal, not skipped) its accuracy was measured
on, so the label page can show a person's accuracy once it rests on enough of them. Models trained before
have none (NULL: their count is not recoverable exactly, since a training drops answers on another pool's
segments); the page shows their accuracy as before.

Revision ID: 0012
Revises: 0011
Create Date: 2026-12-22 07:15:00
"""

from alembic import op
import sqlalchemy as sa
import sqlmodel.sql.sqltypes  # binds sqlmodel; the explicit submodule lets mypy see sqlmodel.sql


revision = '0012'
down_revision = '0011'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('rewardmodel', schema=None) as batch_op:
        batch_op.add_column(sa.Column('heldout_pairs', sa.Integer(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table('rewardmodel', schema=None) as batch_op:
        batch_op.drop_column('heldout_pairs')
