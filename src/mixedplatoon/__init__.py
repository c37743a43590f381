"""Learning-based human-driver modelling and GP-MPC of mixed AV/HV platoons.

One module per pipeline stage; each has a small command line (``python -m mixedplatoon.<stage>``)
that Snakemake calls:

- :mod:`mixedplatoon.ingest`     place and verify ``G1.mat``; convert it to validated CSV logs
- :mod:`mixedplatoon.logs`       the CSV log schema, its validation, resampling
- :mod:`mixedplatoon.identify`   driver-mean profiles, transfer-function fit, ARX discretisation
- :mod:`mixedplatoon.arx`        the ARX model (eq. 2) and its free run
- :mod:`mixedplatoon.gp`         residual data (eq. 4), exact and sparse GP training, export
- :mod:`mixedplatoon.gp_predict` closed-form GP predictors (numpy and CasADi, no torch)
- :mod:`mixedplatoon.evaluate`   RMSE and timing tables, model figures
- :mod:`mixedplatoon.mpc`        nominal MPC and GP-MPC (CasADi QP, built once)
- :mod:`mixedplatoon.closed_loop` the simulated platoon with the ARX+GP human
- :mod:`mixedplatoon.report`     summary.md beside the paper's numbers
- :mod:`mixedplatoon.checks`     artifact contract checks; the command that runs them and the bands
- :mod:`mixedplatoon.bands`      the metric bands of ``workflow/expected.yaml``
- :mod:`mixedplatoon.provenance` atomic writes, per-stage manifests and their verification
"""

__version__ = "0.1.0"
