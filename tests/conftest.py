import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


def run_cli(*args: str, cwd: Path | None = None, timeout: float = 300,
            env_extra: dict | None = None) -> subprocess.CompletedProcess:
    """The real CLI, as a user runs it (a subprocess of this interpreter)."""
    import os

    env = dict(os.environ, **env_extra) if env_extra else None
    return subprocess.run([sys.executable, "-m", "rigsim.cli", *args], capture_output=True, text=True,
                          cwd=cwd or REPO, timeout=timeout, env=env)


@pytest.fixture
def cli():
    return run_cli
