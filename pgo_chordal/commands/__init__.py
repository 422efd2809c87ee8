"""Sub-commands of ``pgo-chordal`` (see :mod:`pgo_chordal.cli`)."""
