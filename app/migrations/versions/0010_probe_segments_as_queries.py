"""probe segments as queries: a segment is a pool segment or one of a checkpoint's stored probe segments

A person is asked about the gaits a traversal produced: a segment row either names its pool index (as every
row before) or the checkpoint whose stored probe rollouts hold it and its index there (``pool_index`` NULL).
Every stored row is a pool segment, so the new columns start NULL. The downgrade removes the probe segments
and every query (and its answer) that put one, which the old schema cannot hold.

Revision ID: 0010
Revises: 0009
Create Date: 2026-12-17 16:30:00
"""

from alembic import op
import sqlalchemy as sa


revision = '0010'
down_revision = '0009'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('segment', schema=None) as batch_op:
        batch_op.add_column(sa.Column('checkpoint_id', sa.Integer(), nullable=True))
        batch_op.add_column(sa.Column('probe_index', sa.Integer(), nullable=True))
        batch_op.alter_column('pool_index', existing_type=sa.Integer(), nullable=True)
        batch_op.create_foreign_key('fk_segment_checkpoint_id_checkpoint', 'checkpoint', ['checkpoint_id'], ['id'])
        batch_op.create_index(batch_op.f('ix_segment_checkpoint_id'), ['checkpoint_id'], unique=False)
        batch_op.create_unique_constraint('uq_segment_checkpoint_probe', ['checkpoint_id', 'probe_index'])


def downgrade() -> None:
    probe_queries = "SELECT q.id FROM query q JOIN segment s ON s.id IN (q.seg_a, q.seg_b) WHERE s.checkpoint_id IS NOT NULL"
    op.execute(f"DELETE FROM preference WHERE query_id IN ({probe_queries})")
    op.execute(f"DELETE FROM query WHERE id IN ({probe_queries})")
    op.execute("DELETE FROM segment WHERE checkpoint_id IS NOT NULL")
    with op.batch_alter_table('segment', schema=None) as batch_op:
        batch_op.drop_constraint('uq_segment_checkpoint_probe', type_='unique')
        batch_op.drop_index(batch_op.f('ix_segment_checkpoint_id'))
        batch_op.drop_constraint('fk_segment_checkpoint_id_checkpoint', type_='foreignkey')
        batch_op.alter_column('pool_index', existing_type=sa.Integer(), nullable=False)
        batch_op.drop_column('probe_index')
        batch_op.drop_column('checkpoint_id')
