"""``python -m ilcbench``: the same as the ``ilcbench`` command."""

from .entry import main

main()
