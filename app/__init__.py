"""The curripo web service (FastAPI + SQLModel + Alembic) over curripo_core."""

__version__ = "0.1.0"
