"""``python -m pgo_chordal.cli``: the ``pgo-chordal`` command."""

import sys

from pgo_chordal.cli import main

sys.exit(main())
