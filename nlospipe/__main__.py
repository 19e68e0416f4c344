"""``python -m nlospipe``: the command line (what ``nlospipe batch`` runs in its workers)."""

from nlospipe.cli import main

main()
