"""Alembic environment: runs the migrations on the connection carmcheck hands over.

carmcheck.store.migrate opens the transaction (SQLite: BEGIN IMMEDIATE; PostgreSQL: an advisory
lock), calls ``alembic.command.upgrade`` with the connection in ``config.attributes``, records
each step in ``schema_migrations`` and commits: all pending migrations land together or not at
all. There is no offline (SQL script) mode.
"""

from alembic import context

from carmcheck.store.migrate import record_step

connection = context.config.attributes["connection"]
context.configure(
    connection=connection,
    on_version_apply=record_step,
    transactional_ddl=True,
)
with context.begin_transaction():  # a no-op: the caller's transaction is already open
    context.run_migrations()
