"""The paper's experiments (Section V): datasets with ground truth, runs, the sweep, the report.

* :mod:`.datasets`  graphs with known ground truth: generated (sphere, torus, 3D grid,
  sim-manhattan) and real benchmarks whose ground truth is their standard optimum;
* :mod:`.variants`  the parametrisation mixes of Section V-D as error-function objects;
* :mod:`.runs`      one optimisation run (dataset x noise x realisation x init x error);
* :mod:`.grid`      the sweep over runs: local process pool or Dask, cached per run;
* :mod:`.report`    Table II (Markdown + CSV) and Figs. 2-4 + the V-D comparison (PNG).

The command line is ``pgo-chordal experiment`` (:mod:`pgo_chordal.cli.experiment`).
"""
