"""Alembic migrations of the metadata schema, run by ``SqlStore.migrate`` whenever a store opens its database."""
