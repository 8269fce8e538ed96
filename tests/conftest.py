import subprocess
import sys
from pathlib import Path

import pytest

import rigsim.base.jit  # noqa: F401  before numba and any saved environment: it sets NUMBA_CPU_NAME for the process

REPO = Path(__file__).resolve().parent.parent


def run_cli(*args: str, cwd: Path | None = None, timeout: float = 300,
            env_extra: dict | None = None) -> subprocess.CompletedProcess:
    """The real CLI, as a user runs it (a subprocess of this interpreter)."""
    import os

    env = dict(os.environ, **env_extra) if env_extra else None
    return subprocess.run([sys.executable, "-m", "rigsim.apps.cli", *args], capture_output=True, text=True,
                          cwd=cwd or REPO, timeout=timeout, env=env)


def run_cli_in_process(*args: str, cwd: Path | None = None, timeout: float | None = None,
                       env_extra: dict | None = None) -> subprocess.CompletedProcess:
    """The same CLI command run in this process by typer's CliRunner, returned as run_cli returns it.

    Seconds less a call than a process (Python, MuJoCo and numba start once per test worker, not per
    call): for tests of what a command does — its files, messages and exit code. What a *process* does
    (signals and kills, no traceback on the terminal, its environment, concurrent runs, user
    controllers imported by path, sweep workers, Rerun) stays with :func:`run_cli`. An exception past the
    CLI's barrier (none should pass it) is a traceback here too (exit 1, the traceback on stderr); the working folder,
    the environment, ``sys.path`` and the figure format are put back after the command.
    """
    import os
    import traceback

    from typer.testing import CliRunner

    from rigsim.outputs import figure_output
    from rigsim.apps.cli import app

    del timeout  # a process's timeout; a command that hangs here hangs the test (pytest-timeout is not used)
    cwd0, path0, environ0, figures0 = os.getcwd(), list(sys.path), dict(os.environ), dict(figure_output.OUTPUT)
    try:
        os.chdir(cwd or REPO)
        res = CliRunner().invoke(app, list(args), env=env_extra, prog_name="rigsim")
    finally:
        os.chdir(cwd0)
        sys.path[:] = path0
        os.environ.clear()
        os.environ.update(environ0)
        figure_output.OUTPUT.update(figures0)
    stderr, code = res.stderr, res.exit_code
    if res.exception is not None and not isinstance(res.exception, SystemExit):
        stderr += "Traceback (most recent call last):\n" + "".join(traceback.format_exception(res.exception))
        code = 1
    return subprocess.CompletedProcess(["rigsim", *args], code, res.stdout, stderr)


@pytest.fixture
def cli():
    """What a command does, run in this process (:func:`run_cli_in_process`); run_cli for a real process."""
    return run_cli_in_process
