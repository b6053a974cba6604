"""Alembic environment: the store hands over its connection, already inside the transaction the migration runs in
(``SqlStore.migrate``), so there is no alembic.ini and no database URL here."""

from alembic import context

connection = context.config.attributes.get("connection")
if connection is None:
    raise RuntimeError("run the migrations through imitator.service.sql_store (SqlStore(url).migrate())")
context.configure(connection=connection, target_metadata=None)
with context.begin_transaction():  # inside the store's transaction: it commits, or rolls back everything
    context.run_migrations()
