"""``python -m rigsim``: the rigsim command."""

from rigsim.apps.cli import main

main()
