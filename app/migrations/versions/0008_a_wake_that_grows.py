"""a traversal that continues a finished one's wake

``POST /traversals {"continue": id}`` grows a finished wake under the current reward models: the new traversal
records which one it continued and how many checkpoints it took from it (its own stages come after them).
Every stored traversal grew from pi_0: NULL and 0.

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-17 12:50:00
"""

from alembic import op
import sqlalchemy as sa


revision = '0008'
down_revision = '0007'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('traversal', schema=None) as batch_op:
        batch_op.add_column(sa.Column('continued_from', sa.Integer(), nullable=True))
        batch_op.add_column(sa.Column('inherited', sa.Integer(), nullable=False, server_default='0'))
        batch_op.create_foreign_key('fk_traversal_continued_from', 'traversal', ['continued_from'], ['id'])


def downgrade() -> None:
    with op.batch_alter_table('traversal', schema=None) as batch_op:
        batch_op.drop_constraint('fk_traversal_continued_from', type_='foreignkey')
        batch_op.drop_column('inherited')
        batch_op.drop_column('continued_from')
