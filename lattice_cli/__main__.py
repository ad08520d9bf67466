"""``python -m lattice_cli ...``: the ``lattice`` command."""

import sys

from lattice_cli import main

sys.exit(main())
