"""Two ``python -m pipeline.tune`` worker processes on one study in a real PostgreSQL
server (started here: ``initdb`` + ``pg_ctl`` in a temp dir, 127.0.0.1 on a free port, as
an unprivileged user when run as root) finish exactly ``--n-trials`` trials."""

from __future__ import annotations

import glob
import os
import pwd
import shutil
import socket
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Iterator, List

import optuna
import pytest
from optuna.trial import TrialState

from pipeline.tune.cli import main
from pipeline.tune.storage import normalize_url
from test_tune import make_project, race_workers

pytestmark = pytest.mark.postgres

PG_BINARIES = ("initdb", "pg_ctl", "postgres")


def _pg_bindir() -> Path:
    """The directory holding initdb, pg_ctl and postgres (PATH, /usr/local/bin or Debian's)."""
    candidates = [Path(p).parent for p in [shutil.which("initdb")] if p]
    candidates += [Path("/usr/local/bin")]
    candidates += sorted((Path(p) for p in glob.glob("/usr/lib/postgresql/*/bin")), reverse=True)
    for d in candidates:
        if all((d / b).exists() for b in PG_BINARIES):
            return d
    pytest.fail("PostgreSQL server binaries (initdb, pg_ctl, postgres) not found in PATH, "
                "/usr/local/bin or /usr/lib/postgresql/*/bin; install Debian's `postgresql` package")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _as_user(cmd: List[str], user: str | None) -> List[str]:
    # postgres refuses to run as root: run the server tools as an unprivileged user
    if user is None:
        return cmd
    # runuser lives in /usr/sbin or /sbin, which a minimal PATH may lack
    runuser = shutil.which("runuser") or shutil.which("runuser", path="/usr/sbin:/sbin") or "runuser"
    return [runuser, "-u", user, "--", *cmd]


@pytest.fixture(scope="module")
def postgres_url() -> Iterator[str]:
    bindir = _pg_bindir()
    user = None
    if os.geteuid() == 0:
        user = next((u for u in ("postgres", "nobody") if _has_user(u)), None)
        if user is None:
            pytest.fail("running as root and neither a 'postgres' nor a 'nobody' user exists")
    # not under pytest's tmp dir: that is private to root (0700), the server user must reach it
    work = Path(tempfile.mkdtemp(prefix="tune-pg-"))
    data, sock = work / "data", work / "sock"
    for d in (work, data, sock):
        d.mkdir(exist_ok=True)
        if user is not None:
            info = pwd.getpwnam(user)
            os.chown(d, info.pw_uid, info.pw_gid)
    port = _free_port()
    init = subprocess.run(_as_user([str(bindir / "initdb"), "-D", str(data), "-U", "tune", "--auth=trust",
                                    "-E", "UTF8", "--no-sync"], user),
                          capture_output=True, text=True, timeout=120, cwd=work)
    if init.returncode != 0:
        shutil.rmtree(work, ignore_errors=True)
        pytest.fail(f"initdb failed ({bindir / 'initdb'} as {user or 'this user'}):\n{init.stderr[-2000:]}")
    opts = f"-h 127.0.0.1 -p {port} -k {sock} -c fsync=off -c max_connections=50"
    start = subprocess.run(_as_user([str(bindir / "pg_ctl"), "-D", str(data), "-o", opts, "-w", "-t", "60",
                                     "-l", str(data / "server.log"), "start"], user),
                           capture_output=True, text=True, timeout=120, cwd=work)
    if start.returncode != 0:
        log = (data / "server.log").read_text() if (data / "server.log").exists() else ""
        shutil.rmtree(work, ignore_errors=True)
        pytest.fail(f"pg_ctl start failed:\n{start.stdout}\n{start.stderr}\n{log[-2000:]}")
    try:
        createdb = bindir / "createdb"
        if createdb.exists():
            subprocess.run([str(createdb), "-h", "127.0.0.1", "-p", str(port), "-U", "tune", "tune"],
                           check=True, capture_output=True, timeout=60)
        else:  # the server alone: create the database through the installed driver
            import psycopg

            with psycopg.connect(host="127.0.0.1", port=port, user="tune", dbname="postgres",
                                 autocommit=True) as conn:
                conn.execute("CREATE DATABASE tune")
        yield f"postgresql://tune@127.0.0.1:{port}/tune"
    finally:
        subprocess.run(_as_user([str(bindir / "pg_ctl"), "-D", str(data), "-m", "fast", "-w", "stop"], user),
                       capture_output=True, timeout=120, cwd=work)
        shutil.rmtree(work, ignore_errors=True)


def _has_user(name: str) -> bool:
    try:
        pwd.getpwnam(name)
        return True
    except KeyError:
        return False


def test_two_workers_on_postgres_finish_exactly_n_trials(postgres_url, tmp_path, capsys):
    project = make_project(tmp_path / "proj")
    n = 4
    cmd = [sys.executable, "-m", "pipeline.tune", "train", "--model", "lstm", "--root", str(project),
           "--profile", "test", "--n-trials", str(n), "--storage", postgres_url, "--study", "pg"]
    workers = [subprocess.Popen(cmd + ["--seed", str(10 * i)], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True) for i in range(2)]
    outs = [w.communicate(timeout=300) for w in workers]
    for w, (out, err) in zip(workers, outs):
        assert w.returncode == 0, err[-3000:]
    study = optuna.load_study(study_name="pg", storage=normalize_url(postgres_url))
    done = study.get_trials(states=(TrialState.COMPLETE, TrialState.PRUNED, TrialState.FAIL))
    assert len(done) == n and sorted(t.number for t in done) == list(range(n))
    assert not study.get_trials(states=(TrialState.RUNNING,))
    assert sum(out.count("[tune] trial ") for out, _ in outs) == n  # a progress line per trial
    # a re-run of the same command does nothing more; no SQLite file appears locally
    assert main(cmd[3:]) == 0
    assert "[tune] trial " not in capsys.readouterr().out
    assert len(study.get_trials(states=(TrialState.COMPLETE, TrialState.PRUNED, TrialState.FAIL))) == n
    assert not list((project / "optuna").glob("*.db"))


def test_racing_worker_processes_on_postgres_finish_exactly_n(postgres_url):
    trials = race_workers(postgres_url, 30)
    done = [t for t in trials if t.state == TrialState.COMPLETE]
    assert len(done) == 30 and sorted(t.number for t in done) == list(range(30))
    assert all(t.state == TrialState.WAITING for t in trials if t.number >= 30)
    assert len({t.params["x"] for t in done}) == 30


def test_the_plain_url_works_for_other_tools(postgres_url):
    """``postgresql://`` as the README writes it, with no driver named: SQLAlchemy's default
    driver is the one the project installs, so ``optuna-dashboard URL`` and ``optuna.load_study``
    open the study the workers wrote."""
    import sqlalchemy

    assert "+" not in postgres_url.split("://")[0]
    engine = sqlalchemy.create_engine(postgres_url)
    with engine.connect() as conn:  # the default driver is importable and reaches the server
        assert conn.execute(sqlalchemy.text("select 1")).scalar() == 1
    engine.dispose()
    assert normalize_url(postgres_url) == postgres_url  # nothing to rewrite
    study = optuna.create_study(study_name="plain", storage=postgres_url, load_if_exists=True)
    study.optimize(lambda t: t.suggest_float("x", 0, 1), n_trials=2)
    assert len(optuna.load_study(study_name="plain", storage=postgres_url).trials) == 2
    try:
        from optuna_dashboard._storage_url import get_storage  # what `optuna-dashboard URL` calls
    except ImportError:
        return  # the dashboard extra is not installed
    loaded = get_storage(postgres_url)
    sid = loaded.get_study_id_from_name("plain")
    assert len(loaded.get_all_trials(sid)) == 2
