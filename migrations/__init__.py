"""Alembic revisions of the Basil schema (``basil db upgrade`` applies them)."""
