"""``python -m rigsim``: the rigsim command."""

from .cli import main

main()
