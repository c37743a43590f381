"""Learning-based human-driver modelling and GP-MPC of mixed AV/HV platoons.

The modules live in one folder per layer, in the order of the DAG; each layer imports only from
its own and lower ones (tests/test_layers.py):

- :mod:`mixedplatoon.core`     the artifact contract and layout, config, provenance, utilities
- :mod:`mixedplatoon.data`     ingest of ``G1.mat``, the CSV logs, data splits, speed profiles
- :mod:`mixedplatoon.models`   ARX, identification, GP corrections, car-following baselines,
  conformal scores, model evaluation
- :mod:`mixedplatoon.control`  the nominal MPC and GP-MPC, their QP formulations and solvers
- :mod:`mixedplatoon.sim`      the simulated platoon, the humans, the closed loop
- :mod:`mixedplatoon.studies`  the experiments' stages (closed loop, scaling, Monte Carlo, ...)
- :mod:`mixedplatoon.report`   metric bands, artifact checks, the summary

A stage runs as ``python -m mixedplatoon.<layer>.<module>`` (docs/layout.md lists them).
"""

__version__ = "0.1.0"
