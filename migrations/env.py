"""Alembic environment: migrations always run on a connection handed over by the caller
(``migrations.upgrade``), inside the caller's transaction, which holds the store's write lock."""

from alembic import context

connection = context.config.attributes.get("connection")
if connection is None:
    raise RuntimeError("run these migrations through migrations.upgrade(connection), not the alembic command")

context.configure(connection=connection)
with context.begin_transaction():
    context.run_migrations()
