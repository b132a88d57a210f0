"""Where studies live: an RDB storage URL (SQLite file by default, PostgreSQL for many machines).

The storage is opened (and a PostgreSQL server reached) before anything is written, so a
bad URL fails with one message.  Heartbeats let a later worker mark the trials of a killed
worker as failed instead of leaving them RUNNING forever.
"""

from __future__ import annotations

import importlib.util
import random
import time
import warnings
from pathlib import Path
from typing import Optional

import optuna
import sqlalchemy

HEARTBEAT_S = 10  # a running trial records a heartbeat this often
GRACE_S = 60  # ...and counts as stale (-> FAIL) after this long without one
OPEN_ATTEMPTS = 3


class StorageError(RuntimeError):
    """The storage URL is unusable or its server unreachable."""


def default_storage_url(root: Path, study: str) -> str:
    """``sqlite:///<root>/optuna/<study>.db`` (absolute, so the cwd does not matter)."""
    return f"sqlite:///{(Path(root).resolve() / 'optuna' / f'{study}.db')}"


def display_url(url: str) -> str:
    """The URL without a password, for messages."""
    try:
        return sqlalchemy.engine.make_url(url).render_as_string(hide_password=True)
    except Exception:  # noqa: BLE001 - only for display
        return url


def normalize_url(url: str) -> str:
    """``postgresql://`` with an installed driver.  SQLAlchemy >= 2.1 defaults to psycopg 3,
    which the project installs (``psycopg[binary]``), so the URL is kept as written and other
    tools (``optuna-dashboard``, ``optuna``) open it too; only where psycopg 3 is missing and
    psycopg2 is present is the driver named (``postgresql+psycopg2://``)."""
    check_url(url)
    parsed = sqlalchemy.engine.make_url(url)
    if parsed.drivername == "postgresql" and importlib.util.find_spec("psycopg") is None \
            and importlib.util.find_spec("psycopg2") is not None:
        return parsed.set(drivername="postgresql+psycopg2").render_as_string(hide_password=False)
    return url


def check_url(url: str) -> str:
    """The URL's backend (``sqlite`` or ``postgresql``); StorageError for anything else."""
    try:
        parsed = sqlalchemy.engine.make_url(url)
    except sqlalchemy.exc.ArgumentError as exc:
        raise StorageError(f"--storage: '{url}' is not a database URL ({exc})") from None
    backend = parsed.get_backend_name()
    if backend not in ("sqlite", "postgresql"):
        raise StorageError(f"--storage: '{display_url(url)}': use sqlite:///FILE or postgresql://USER@HOST:PORT/DB")
    if backend == "sqlite" and not parsed.database:
        raise StorageError("--storage: an in-memory SQLite database cannot hold a study; give a file")
    return backend


def probe(url: str, timeout_s: float = 5.0) -> None:
    """Connect once without creating anything (no tables, no file); StorageError if it fails."""
    backend = check_url(url)
    if backend == "sqlite":
        db = Path(sqlalchemy.engine.make_url(url).database or "")
        parent = db.parent if db.parent != Path("") else Path(".")
        # the directory is created later, once all input is checked; it must be creatable
        existing = next((p for p in [parent, *parent.parents] if p.exists()), None)
        if existing is None or not existing.is_dir():
            raise StorageError(f"--storage: cannot create {db}: {existing} is not a directory")
        return
    try:
        engine = sqlalchemy.create_engine(normalize_url(url),
                                          connect_args={"connect_timeout": int(max(1, timeout_s))})
    except ImportError as exc:
        raise StorageError(f"--storage: no PostgreSQL driver for {display_url(url)} ({exc}); "
                           "pip install 'psycopg[binary]'") from None
    try:
        with engine.connect():
            pass
    except sqlalchemy.exc.SQLAlchemyError as exc:
        reason = str(getattr(exc, "orig", exc)).strip().splitlines()[0]
        raise StorageError(f"--storage: cannot reach {display_url(url)}: {reason}") from None
    finally:
        engine.dispose()


def open_storage(url: str, heartbeat: bool = True) -> optuna.storages.RDBStorage:
    """The RDB storage (tables created on first use; SQLite's directory created)."""
    backend = check_url(url)
    kwargs: dict = {}
    if backend == "sqlite":
        db = Path(sqlalchemy.engine.make_url(url).database or "")
        db.parent.mkdir(parents=True, exist_ok=True)
        # several local workers write to one file: wait for the lock instead of failing
        kwargs["engine_kwargs"] = {"connect_args": {"timeout": 60}}
    else:
        kwargs["engine_kwargs"] = {"connect_args": {"connect_timeout": 10}, "pool_pre_ping": True}
    if heartbeat:
        kwargs.update(heartbeat_interval=HEARTBEAT_S, grace_period=GRACE_S)
    for attempt in range(OPEN_ATTEMPTS):
        try:
            with warnings.catch_warnings():  # heartbeats are flagged experimental
                warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)
                return optuna.storages.RDBStorage(normalize_url(url), **kwargs)
        except Exception as exc:  # noqa: BLE001 - sqlalchemy/optuna raise many types here
            # workers starting together on a fresh database race to create its tables
            if attempt == OPEN_ATTEMPTS - 1:
                raise StorageError(f"--storage: cannot open {display_url(url)}: {exc}") from None
            time.sleep(0.5 + random.random())
    raise AssertionError("unreachable")


def study_exists(storage: optuna.storages.BaseStorage, name: str) -> Optional[int]:
    """The study's id, or None when no study of that name is stored."""
    try:
        return storage.get_study_id_from_name(name)
    except KeyError:
        return None
