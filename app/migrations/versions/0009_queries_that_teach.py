"""queries that teach: why a pair was asked, and each reward model's ensemble and prepared pairs

A query records its purpose (uniform, first, active, heldout): the service reports accuracy on the held-out
ones and never trains on them. A reward model records how many models of the user its bank file holds (an
ensemble) and the pairs it disagrees on most, prepared by the worker. Every stored query was drawn uniformly
at random, and every stored model is one model: the columns' defaults.

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-17 13:00:00
"""

from alembic import op
import sqlalchemy as sa
import sqlmodel.sql.sqltypes  # binds sqlmodel; the explicit submodule lets mypy see sqlmodel.sql


revision = '0009'
down_revision = '0008'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('query', schema=None) as batch_op:
        batch_op.add_column(
            sa.Column('purpose', sqlmodel.sql.sqltypes.AutoString(length=16), nullable=False, server_default='uniform')
        )
    with op.batch_alter_table('rewardmodel', schema=None) as batch_op:
        batch_op.add_column(sa.Column('members', sa.Integer(), nullable=False, server_default='1'))
        batch_op.add_column(sa.Column('query_plan', sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table('rewardmodel', schema=None) as batch_op:
        batch_op.drop_column('query_plan')
        batch_op.drop_column('members')
    with op.batch_alter_table('query', schema=None) as batch_op:
        batch_op.drop_column('purpose')
