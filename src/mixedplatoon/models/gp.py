"""Command line of stage ``gp``: residual data (eq. 4), exact and sparse GP corrections, export.

The GP ``g(a_{k-1})`` with ``a_{k-1} = (v_H[k-1], v_AV2[k-1])`` learns what the free-running ARX
misses: its targets are ``v_H[k] - ARX[k]`` on the training logs. Both models are zero-mean GPs
with the ARD squared-exponential kernel (GPyTorch ``ScaleKernel(RBFKernel)``) and a Gaussian
likelihood, in float64:

- exact: GPyTorch ``ExactGP``; hyperparameters maximise the exact marginal likelihood
  (Cholesky of the whole training set), L-BFGS-B from deterministic starts, keep the best;
- sparse: GPyTorch SGPR (``InducingPointKernel``) with ``n_inducing`` inducing points whose
  locations are optimised, by the VFE bound (Titsias 2009, GPyTorch's SGPR objective) or by the
  FITC marginal likelihood; the posterior is GPyTorch's SGPR posterior (its default diagonal
  correction, i.e. training points weighted by ``sigma^2 + diag(K - Q)``).

Each trained model is exported as a :class:`~mixedplatoon.models.gp_predict.GPPredictor`
(closed-form mean and variance, no torch), and checked against the GPyTorch posterior before it is
written.

Command line (Snakemake rule ``train_gp_models``)::

    python -m mixedplatoon.models.gp --dataset data/raw/g1 --arx results/<v>/identify/arx.json \\
        --params '<json>' --out-dir results/<v>/gp

A data split's job (rule ``fit_split_models``) adds ``--identify-params '<identify json>'
--fig-dir <dir>``: the identify stage runs first, in the same process, writing the folder of
``--arx`` and its figures into ``--fig-dir`` as its own command line would
(:func:`mixedplatoon.models.gp_stage.identify_then_run`), so the split pays Python's and the
libraries' start-up once.

``--params``: :class:`mixedplatoon.models.gp_settings.GPSettings` (an unknown or missing key is
refused). The stage's modules, one job each: :mod:`~mixedplatoon.models.gp_settings` (parameters),
:mod:`~mixedplatoon.models.gp_data` (training data, hyperparameters' units),
:mod:`~mixedplatoon.models.gp_exact` and :mod:`~mixedplatoon.models.gp_sparse` (the fits),
:mod:`~mixedplatoon.models.gp_reference` (GPyTorch models), :mod:`~mixedplatoon.models.gp_export`
(closed forms), :mod:`~mixedplatoon.models.gp_stage` (the stage), the kernel
:mod:`~mixedplatoon.core.kernels` and the published plant's model
:mod:`~mixedplatoon.models.constant_mean_gp`.
"""

from __future__ import annotations

import json
from pathlib import Path

from mixedplatoon.core.cli import add_shared, run_guarded, stage_parser
from mixedplatoon.data.logs import LogValidationError
from mixedplatoon.models.gp_stage import identify_then_run, run
from mixedplatoon.models.scoring import GPTrainingError


def main(argv: list[str] | None = None) -> int:
    """Run the stage (:func:`~mixedplatoon.models.gp_stage.run`, or
    :func:`~mixedplatoon.models.gp_stage.identify_then_run` with ``--identify-params``); exit status
    2 on invalid input."""
    parser = stage_parser(__spec__.name, __doc__)
    add_shared(parser, "--dataset", "--arx", "--params", "--description")
    parser.add_argument("--out-dir", type=Path, required=True)
    parser.add_argument("--calibration", type=Path,
                        help="plant_calibration.json (exact.hyperparameters: calibrated)")
    parser.add_argument("--identify-params",
                        help="identify stage parameters as JSON: identify first, writing --arx")
    parser.add_argument("--fig-dir", type=Path, help="the identify stage's figures (with "
                                                     "--identify-params)")
    args = parser.parse_args(argv)
    if (args.identify_params is None) != (args.fig_dir is None):
        parser.error("--identify-params and --fig-dir go together")
    if args.identify_params is None:
        def work():
            run(args.dataset, args.arx, json.loads(args.params), args.out_dir,
                args.description, args.calibration)
    else:
        def work():
            identify_then_run(args.dataset, json.loads(args.identify_params), args.fig_dir,
                              args.arx, json.loads(args.params), args.out_dir,
                              args.description, args.calibration)
    return run_guarded("gp: invalid input", work, (LogValidationError, GPTrainingError))


if __name__ == "__main__":
    raise SystemExit(main())
