"""The store's revisions, oldest first (alembic skips this file)."""
