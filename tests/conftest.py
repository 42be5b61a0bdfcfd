import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def run_cli(*args, timeout=600, **kw):
    """Run the real `featherfall` command in a subprocess; returns CompletedProcess."""
    return subprocess.run([sys.executable, "-m", "featherfall.cli", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, **kw)


@pytest.fixture(scope="session")
def tiny_db(tmp_path_factory):
    """A tiny database built once per test session, in process."""
    from featherfall.database.build import build_database
    from featherfall.database.config import make_config

    out = tmp_path_factory.mktemp("db") / "tiny.npz"
    build_database(make_config("tiny"), out, workers=0)
    return out
