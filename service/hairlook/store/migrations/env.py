"""Alembic environment: runs on the connection hairlook.store.migrate.upgrade passes in ``config.attributes``
(inside its locked transaction), or, for alembic commands run by hand, on the URL in ``sqlalchemy.url``."""

from __future__ import annotations

from alembic import context

from hairlook.store.models import Base


def _run(connection) -> None:
    context.configure(connection=connection, target_metadata=Base.metadata, render_as_batch=True,
                      compare_type=True)
    with context.begin_transaction():
        context.run_migrations()


def main() -> None:
    config = context.config
    if context.is_offline_mode():
        context.configure(url=config.get_main_option("sqlalchemy.url"), target_metadata=Base.metadata,
                          literal_binds=True, render_as_batch=True)
        with context.begin_transaction():
            context.run_migrations()
        return
    connection = config.attributes.get("connection")
    if connection is not None:
        _run(connection)
        return
    url = config.get_main_option("sqlalchemy.url")
    if not url:
        raise RuntimeError("no connection: run migrations through hairlook.store.migrate.upgrade(engine), or "
                           "build the config with hairlook.store.migrate.alembic_config(url)")
    from hairlook.store.db import create_store_engine
    from hairlook.store.migrate import locked_connection

    engine = create_store_engine(url)
    try:
        with locked_connection(engine) as conn:
            _run(conn)
    finally:
        engine.dispose()


main()
