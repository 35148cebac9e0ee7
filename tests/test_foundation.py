"""The house itself: the CLI, migrations recorded in the database, the health endpoint."""
import sqlite3
import subprocess
import sys

from fastapi.testclient import TestClient

from backend.app import create_app
from backend.store.migrate import applied, available, migrate


def test_migrations_apply_once_and_are_recorded(tmp_path):
    conn = sqlite3.connect(tmp_path / "t.db")
    first = migrate(conn)
    assert first == [n for n, _, _ in available()]
    assert migrate(conn) == []  # idempotent
    assert applied(conn) == first


def test_health_answers():
    client = TestClient(create_app())
    r = client.get("/api/health")
    assert r.status_code == 200 and r.json()["status"] == "ok"


def test_cli_unknown_command_fails():
    r = subprocess.run([sys.executable, "-m", "backend.cli", "no-such-command"], capture_output=True, text=True)
    assert r.returncode != 0 and "invalid choice" in r.stderr


def test_cli_file_system_errors_are_one_line_not_a_traceback(tmp_path):
    # A directory where a file is expected: the user's mistake, named with its path.
    r = subprocess.run([sys.executable, "-m", "backend.cli", "sign", "7", "--out", str(tmp_path)],
                       capture_output=True, text=True)
    assert r.returncode == 1
    assert "Traceback" not in r.stderr
    assert r.stderr.strip().startswith("tableside sign: error:") and str(tmp_path) in r.stderr, r.stderr
    assert list(tmp_path.iterdir()) == []  # nothing half-written beside it


def test_the_cli_runs_numpy_with_one_blas_thread_unless_told_otherwise():
    # Set before numpy loads OpenBLAS (backend.cli's first lines); a user's own value wins.
    code = ("import sys, os; import backend.cli; import numpy; "
            "print(os.environ['OPENBLAS_NUM_THREADS'], os.environ['OMP_NUM_THREADS'])")
    env = {k: v for k, v in __import__("os").environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert r.returncode == 0 and r.stdout.split() == ["1", "1"], r.stderr
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       env={**env, "OPENBLAS_NUM_THREADS": "2"})
    assert r.stdout.split() == ["2", "1"], r.stderr
    # nothing imported by the package before backend.cli may have loaded numpy already
    r = subprocess.run([sys.executable, "-c", "import sys, backend; print('numpy' in sys.modules)"],
                       capture_output=True, text=True, env=env)
    assert r.stdout.strip() == "False", r.stderr
