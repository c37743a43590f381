"""Where every artifact lives under ``results/``: the path half of the artifact contract.

The rules ask these records for their inputs and outputs, and the checks and the report read the
artifacts through them, so a path is spelled once (DESIGN.md section 3; docs/layout.md lists
what each stage writes). Paths are strings, so they may hold Snakemake wildcards: a rule builds
``variant_layout(RESULTS, "{variant}")`` and gets ``results/{variant}/identify/arx.json``; the
report builds ``variant_layout("results", "consistent")``.

- :class:`ResultsLayout`: the root (``results/``, ``results/<preset>/``, ``results/<dataset>/``)
  and what sits directly under it: the checks, the summary, the expected-output list, the data
  splits' descriptions, the logs of jobs that belong to no variant.
- :class:`RunLayout`: one run's stage folders: a variant's main run (``results/<v>``) or one data
  split's (``results/<v>/generalisation/<split>``): identification, GP, evaluation.
- :class:`VariantLayout`: a variant's main run, with its closed loop and studies;
  :class:`SafetyLayout` its Monte Carlo folder.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

#: Results of the default dataset go to ``results/``; another dataset's to ``results/<name>/``.
DEFAULT_DATASET = "g1"

#: File names a stage writes into its own folder (its command line names the folder): every
#: stage's manifest, the results root's files, the identify, gp and evaluate stages' files.
MANIFEST = "manifest.json"
EXPECTED_OUTPUTS, CHECKS, SUMMARY = "outputs.json", "checks.json", "summary.md"
TF_JSON, ARX_JSON, ARX_RMSE_CSV = "tf.json", "arx.json", "arx_rmse.csv"
GP_TRAINING_JSON = "training.json"
RMSE_CSV, GP_TIMING_CSV = "rmse.csv", "gp_timing.csv"


def gp_npz_name(kind: str) -> str:
    """The gp stage's arrays: ``kind`` exact | sparse (the exported predictors) | residuals
    (the eq. 4 training data)."""
    return f"{kind}.npz"


def results_root(preset: str | None = None, dataset: str = DEFAULT_DATASET) -> str | Path:
    """``results``, then the preset's folder (``--config preset=smoke``), then the dataset's
    (any dataset but the default), so two studies live side by side."""
    parts = ["results", *([preset] if preset else []),
             *([dataset] if dataset != DEFAULT_DATASET else [])]
    return "/".join(parts)


class _Layout:
    """A folder of results: paths under it have the type of ``root`` (a ``str`` in the rules,
    where they may hold wildcards; a :class:`~pathlib.Path` in the stages and the report)."""

    root: str | Path

    def _at(self, relative: str) -> str | Path:
        return type(self.root)(f"{self.root}/{relative}")


@dataclasses.dataclass(frozen=True)
class ResultsLayout(_Layout):
    """The results root and the files directly under it."""

    root: str | Path

    @property
    def checks_json(self) -> str | Path:
        return self._at(CHECKS)

    @property
    def summary_md(self) -> str | Path:
        return self._at(SUMMARY)

    @property
    def outputs_json(self) -> str | Path:
        """Every output the DAG expects (``provenance verify`` reads it)."""
        return self._at(EXPECTED_OUTPUTS)

    def split_description(self, split: str) -> str | Path:
        """A data split's train and test logs (``dataset.json``), the same for every variant."""
        return self._at(f"generalisation/{split}/dataset.json")

    def split_description_manifest(self, split: str) -> str | Path:
        return self._at(f"generalisation/{split}/{MANIFEST}")

    def log(self, job: str) -> str | Path:
        """The log of a job that belongs to no variant."""
        return self._at(f"logs/{job}.log")

    def benchmark(self, job: str) -> str | Path:
        return self._at(f"benchmarks/{job}.tsv")

    def variant(self, variant: str) -> VariantLayout:
        return VariantLayout(self._at(variant))


@dataclasses.dataclass(frozen=True)
class RunLayout(_Layout):
    """One run's stage folders under ``root``: identification, GP, evaluation, tables, figures."""

    root: str | Path

    def stage_dir(self, stage: str) -> str | Path:
        """A stage's folder (it holds the stage's ``manifest.json``)."""
        return self._at(f"{stage}")

    def manifest(self, stage: str) -> str | Path:
        return self._at(f"{stage}/{MANIFEST}")

    @property
    def tables_dir(self) -> str | Path:
        return self._at("tables")

    def table(self, name: str) -> str | Path:
        """``tables/<name>``, e.g. ``table("rmse.csv")``."""
        return self._at(f"tables/{name}")

    @property
    def figures_dir(self) -> str | Path:
        return self._at("figures")

    def figure(self, name: str, ext: str = "png") -> str | Path:
        return self._at(f"figures/{name}.{ext}")

    @property
    def evaluate_figures_dir(self) -> str | Path:
        """A data split's evaluation figures: a folder of their own, emptied by each run (the
        per-log figures are named by the split's logs, so they are not outputs of the DAG)."""
        return self._at("figures/evaluate")

    def evaluate_figure(self, name: str, ext: str = "png") -> str | Path:
        return self._at(f"figures/evaluate/{name}.{ext}")

    # --- identify ---
    @property
    def tf_json(self) -> str | Path:
        return self._at(f"identify/{TF_JSON}")

    @property
    def arx_json(self) -> str | Path:
        return self._at(f"identify/{ARX_JSON}")

    @property
    def arx_rmse_csv(self) -> str | Path:
        return self._at(f"identify/{ARX_RMSE_CSV}")

    @property
    def car_following_json(self) -> str | Path:
        """The IDM and Gipps parameters fitted on the logs."""
        return self._at("identify/car_following.json")

    # --- gp ---
    def gp_npz(self, kind: str) -> str | Path:
        """The exported predictors and training data: ``kind`` exact | sparse | residuals."""
        return self._at(f"gp/{gp_npz_name(kind)}")

    @property
    def gp_training_json(self) -> str | Path:
        return self._at(f"gp/{GP_TRAINING_JSON}")

    # --- control ---
    @property
    def conformal_json(self) -> str | Path:
        """The conformal quantiles of the run's HV predictor (rule calibrate_conformal)."""
        return self._at("control/conformal.json")

    # --- evaluate ---
    @property
    def rmse_csv(self) -> str | Path:
        return self.table(RMSE_CSV)

    @property
    def spacing_rmse_csv(self) -> str | Path:
        """The car-following models' spacing RMSE (m) on the test logs."""
        return self.table("spacing_rmse.csv")

    @property
    def gp_timing_csv(self) -> str | Path:
        return self.table(GP_TIMING_CSV)


@dataclasses.dataclass(frozen=True)
class VariantLayout(RunLayout):
    """A variant's main run (``results/<v>``): the run's stages, then its studies."""

    def split(self, split: str) -> RunLayout:
        """A data split's run (``generalisation/<split>``), with the same stage folders."""
        return RunLayout(self._at(f"generalisation/{split}"))

    @property
    def generalisation_dir(self) -> str | Path:
        return self._at("generalisation")

    @property
    def generalisation_findings_json(self) -> str | Path:
        return self._at("generalisation/findings.json")

    def log(self, job: str) -> str | Path:
        return self._at(f"logs/{job}.log")

    def benchmark(self, job: str) -> str | Path:
        return self._at(f"benchmarks/{job}.tsv")

    # --- the variant's tables (tables/<name>.csv) ---
    @property
    def closed_loop_csv(self) -> str | Path:
        return self.table("closed_loop.csv")

    @property
    def solver_benchmark_csv(self) -> str | Path:
        return self.table("mpc_solver_benchmark.csv")

    @property
    def sensitivity_csv(self) -> str | Path:
        return self.table("closed_loop_sensitivity.csv")

    @property
    def scaling_csv(self) -> str | Path:
        return self.table("scaling.csv")

    @property
    def generalisation_csv(self) -> str | Path:
        return self.table("generalisation.csv")

    @property
    def published_comparison_csv(self) -> str | Path:
        return self.table("published_comparison.csv")

    @property
    def prediction_coverage_csv(self) -> str | Path:
        return self.table("prediction_coverage.csv")

    @property
    def safety_csv(self) -> str | Path:
        return self.table("safety.csv")

    @property
    def batch_benchmarks_dir(self) -> str | Path:
        """The Monte Carlo batches' benchmarks: a folder of their own (there are many)."""
        return self._at("benchmarks/safety")

    def batch_log(self, scenario: str, cell: str, batch: int | str) -> str | Path:
        return self._at(f"logs/safety/{scenario}_{cell}_batch{batch}.log")

    def batch_benchmark(self, scenario: str, cell: str, batch: int | str) -> str | Path:
        return self._at(f"benchmarks/safety/{scenario}_{cell}_batch{batch}.tsv")

    @property
    def sumo_check_json(self) -> str | Path:
        """SUMO's IDM against the project's IDM plant (rule check_sumo_idm)."""
        return self._at("sumo/check_idm.json")

    # --- closed loop ---
    def closed_loop_dir(self, scenario: str) -> str | Path:
        return self._at(f"closed_loop/{scenario}")

    def closed_loop_trace(self, scenario: str, controller: str, ext: str = "csv") -> str | Path:
        """A controller's run: ``csv`` one row per step, ``json`` the run's record."""
        return self._at(f"closed_loop/{scenario}/{controller}.{ext}")

    # --- published runs ---
    @property
    def plant_calibration_json(self) -> str | Path:
        return self._at("published/plant_calibration.json")

    # --- Monte Carlo ---
    @property
    def safety(self) -> SafetyLayout:
        return SafetyLayout(self._at("safety"))


#: The files of a Monte Carlo batch folder and of a prepared human's folder (written by
#: :mod:`mixedplatoon.studies.monte_carlo`, read by :mod:`mixedplatoon.studies.safety`).
BATCH_ROWS, BATCH_RECORD = "rows.csv", "run.json"
BATCH_FILES = (BATCH_ROWS, BATCH_RECORD, MANIFEST)
HUMAN_DATA, HUMAN_INFO = "human.npz", "human.json"
HUMAN_FILES = (HUMAN_DATA, HUMAN_INFO, MANIFEST)


@dataclasses.dataclass(frozen=True)
class SafetyLayout(_Layout):
    """A variant's Monte Carlo folder (``<v>/safety``): humans, cells, batches, findings."""

    root: str | Path

    def human_dir(self, human: str) -> str | Path:
        """A random human's prepared data: :data:`HUMAN_FILES`."""
        return self._at(f"humans/{human}")

    def human_file(self, human: str, name: str) -> str | Path:
        return self._at(f"humans/{human}/{name}")

    def cell_csv(self, scenario: str, cell: str) -> str | Path:
        """A cell's runs (``<controller>_<human>_p<p_def>``), collected from its batches."""
        return self._at(f"{scenario}/{cell}.csv")

    def batch_dir(self, scenario: str, cell: str, batch: int | str) -> str | Path:
        """One batch of a cell's seeds: :data:`BATCH_FILES`."""
        return self._at(f"{scenario}/batches/{cell}/batch{batch}")

    def batch_file(self, scenario: str, cell: str, batch: int | str, name: str) -> str | Path:
        return self._at(f"{scenario}/batches/{cell}/batch{batch}/{name}")

    @property
    def findings_json(self) -> str | Path:
        return self._at("findings.json")

    @property
    def throughput_json(self) -> str | Path:
        return self._at("throughput.json")

    @property
    def manifest(self) -> str | Path:
        return self._at(MANIFEST)


def variant_layout(results: str, variant: str) -> VariantLayout:
    """The layout of ``variant``'s main run under the results root ``results``."""
    return ResultsLayout(results).variant(variant)
