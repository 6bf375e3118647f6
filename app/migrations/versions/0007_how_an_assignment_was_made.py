"""how an assignment was made, and the labels a reward model read

A user's served checkpoint comes from a traversal that covered the user (Eq. serve over its own probes) or,
for a user who joined after that traversal, from onboarding (Eq. serve over the wake's stored probe
segments, read by the user's own model). Every stored assignment was a traversal's: the column's default.
A reward model records the highest preference id its training read (``labels_through``: an undo says whether
the model learned from the answer it removes); models trained before have none (NULL).

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-17 09:40:00
"""

from alembic import op
import sqlalchemy as sa
import sqlmodel.sql.sqltypes  # binds sqlmodel; the explicit submodule lets mypy see sqlmodel.sql


revision = '0007'
down_revision = '0006'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('assignment', schema=None) as batch_op:
        batch_op.add_column(
            sa.Column('how', sqlmodel.sql.sqltypes.AutoString(length=16), nullable=False, server_default='traversal')
        )
    with op.batch_alter_table('rewardmodel', schema=None) as batch_op:
        batch_op.add_column(sa.Column('labels_through', sa.Integer(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table('rewardmodel', schema=None) as batch_op:
        batch_op.drop_column('labels_through')
    with op.batch_alter_table('assignment', schema=None) as batch_op:
        batch_op.drop_column('how')
