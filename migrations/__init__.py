"""Alembic migrations of the memory store's database.

There is no ``alembic.ini``: ``alembic_config()`` builds the configuration in code, so the scripts are
found wherever the package is installed. The store upgrades itself on open; by hand::

    from alembic import command
    import migrations
    command.revision(migrations.alembic_config(), message="add a column")   # a new revision file
"""

from __future__ import annotations

from pathlib import Path

from alembic import command
from alembic.config import Config
import sqlalchemy as sa

SCRIPT_LOCATION = Path(__file__).resolve().parent


def alembic_config(connection: sa.Connection | None = None) -> Config:
    config = Config()
    config.set_main_option("script_location", str(SCRIPT_LOCATION))
    config.attributes["connection"] = connection
    return config


def upgrade(connection: sa.Connection, revision: str = "head") -> None:
    """Migrate the database behind ``connection`` to ``revision``, inside its current transaction."""
    command.upgrade(alembic_config(connection), revision)
