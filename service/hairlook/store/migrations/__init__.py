"""Alembic environment of the job store (env.py) and its revisions (versions/); run by hairlook.store.migrate."""
