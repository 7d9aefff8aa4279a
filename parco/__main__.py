"""``python -m parco``: the same as the ``parco`` command."""

import sys

from parco.cli import main

main(sys.argv[1:])
