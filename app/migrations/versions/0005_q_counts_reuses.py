"""q counts reuses

Data only: TraversalConfig.q used to count every stage on one reward model (q = 2: one reuse); it now
counts reuses after the first stage, as the paper says (q = 2: two reuses; No reuse = q 0). Every stored
traversal's params.q is rewritten to the new meaning (q - 1; a row without q gets the old default's, 1),
so the rows say what ran and queued ones keep their behaviour; downgrade adds 1.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-15 07:21:06.875778
"""

from alembic import op
import sqlalchemy as sa
import sqlmodel.sql.sqltypes  # binds sqlmodel; the explicit submodule lets mypy see sqlmodel.sql


revision = '0005'
down_revision = '0004'
branch_labels = None
depends_on = None


def _shift_q(delta: int) -> None:
    bind = op.get_bind()
    traversal = sa.table("traversal", sa.column("id", sa.Integer), sa.column("params", sa.JSON))
    for row_id, params in bind.execute(sa.select(traversal.c.id, traversal.c.params)).all():
        if not isinstance(params, dict):
            continue
        # a row without q was made under the old default, q = 2 stages: the new q = 1 (one reuse)
        q = params.get("q", 2 if delta < 0 else 1)
        if isinstance(q, int):
            new = {**params, "q": max(0, q + delta)}
            bind.execute(traversal.update().where(traversal.c.id == row_id).values(params=new))


def upgrade() -> None:
    _shift_q(-1)


def downgrade() -> None:
    _shift_q(+1)
