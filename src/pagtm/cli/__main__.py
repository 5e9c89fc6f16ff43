"""``python -m pagtm.cli``: the pagtm command."""

from . import main

main()
