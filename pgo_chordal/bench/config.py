"""The benchmark's datasets, solver sets and constants (``pgo-chordal bench``, :mod:`pgo_chordal.bench.benchmark`)."""

from __future__ import annotations

PUBLIC_DATASETS = ("tinyGrid3D", "smallGrid3D", "parking-garage", "sphere2500", "torus3D")
# the simulator's garage drive (SimConfig(), seed 7): the graph behind bags/garage_sim.mcap, 717 keyframes
GARAGE_SIM = "garage-sim"
SYNTHETIC_SIZES = {"synthetic-10k": 10_000, "synthetic-50k": 50_000, "synthetic-200k": 200_000}
# the datasets that also get the time-to-solution runs by default: every public one and the simulated garage
TTS_DATASETS = (*PUBLIC_DATASETS, GARAGE_SIM)
DEFAULT_DATASETS = (*TTS_DATASETS, *SYNTHETIC_SIZES)
QUICK_DATASETS = ("smallGrid3D",)

# solver -> (library, what it runs)
PERITER_SOLVERS = ("ours-chordal-gn", "ours-standard-gn", "g2o-gn", "gtsam-gn")
TTS_RUNS = (  # (solver, initial estimate)
    ("ours-standard-gn", "file"),
    ("ours-standard-lm", "file"),
    ("ours-chordal-gn", "chordal"),
    ("ours-chordal-then-standard", "chordal"),
    ("g2o-gn", "file"),
    ("g2o-lm", "file"),
    ("gtsam-gn", "file"),
    ("gtsam-lm", "file"),
    ("gtsam-lm", "chordal"),
    ("gtsam-lm", "InitializePose3"),  # what GTSAM users run: its own chordal initialisation, then LM
)
GAUGE_PRIOR_SIGMA = 1e-6
