# Helpers shared by the rules: config validation, per-variant parameters, target lists.

import ast
import copy
import functools
import json
from pathlib import Path

from snakemake.utils import update_config

from mixedplatoon.core.config import stage_params
from mixedplatoon.report.config_checks import validate_config
from mixedplatoon.core.layout import DEFAULT_DATASET, ResultsLayout, results_root
from mixedplatoon.data.logs import description_file, log_path

# A run preset (`--config preset=smoke`): its overrides, then the command line's again, so an
# explicit --config value beats the preset's.
PRESET = config.get("preset")
if PRESET:
    if PRESET not in config.get("presets", {}):
        raise ValueError(
            f"config preset: {PRESET!r} is not defined under 'presets' "
            f"(defined: {sorted(config.get('presets', {}))})"
        )
    update_config(config, copy.deepcopy(config["presets"][PRESET]))
    update_config(config, copy.deepcopy(workflow.config_settings.overwrite_config))
validate_config(
    config,
    Path(workflow.basedir) / "workflow/schemas/config.schema.yaml",
    dataset_dir=f"data/raw/{config['dataset']['name']}",
)

PACKAGE = "src/mixedplatoon"
# Timed jobs ask for this many threads so nothing runs beside them: Snakemake caps a job's
# threads at --cores (workflow.cores would break commands run without --cores, like --report).
ALL_CORES = 1024
VARIANTS = list(config["run_variants"])
DATASET = config["dataset"]
DATASET_DIR = f"data/raw/{DATASET['name']}"
LOG_IDS = sorted(set(DATASET["train"]) | set(DATASET["test"]))
# Where this dataset's results go: results/ for the default dataset, results/<name>/ for any
# other, so two studies live side by side (README, "Your own data"); a preset's under
# results/<preset>/. Every rule's paths come from the layout (mixedplatoon.core.layout): RES for the
# files under the root, V for a variant's (its `{variant}` wildcard left for Snakemake; a shell
# command gets a folder as a param, which Snakemake fills in); the checks and the report get
# RESULTS as --results and build the same layout.
RESULTS = results_root(PRESET, DATASET["name"])
RES = ResultsLayout(RESULTS)
V = RES.variant("{variant}")
# Top-level folders of results/ that a dataset's results/<name>/ must not land on.
RESERVED_RESULT_DIRS = {
    *config["variants"],
    *config.get("presets", {}),
    "logs",
    "benchmarks",
    "report",
    "generalisation",
}
if DATASET["name"] != DEFAULT_DATASET and DATASET["name"] in RESERVED_RESULT_DIRS:
    raise ValueError(
        f"config dataset.name: {DATASET['name']!r} would put its results in results/"
        f"{DATASET['name']}/, a folder of the default dataset's results; expected a name other "
        f"than {sorted(RESERVED_RESULT_DIRS)}"
    )

unknown_variants = sorted(set(VARIANTS) - set(config["variants"]))
if unknown_variants:
    raise ValueError(
        f"config run_variants: {unknown_variants} not defined under 'variants' "
        f"(defined: {sorted(config['variants'])})"
    )


wildcard_constraints:
    variant="|".join(VARIANTS),


def stage_params_json(stage):
    """A params function for a rule: the stage's parameters as canonical JSON.

    Snakemake reruns a job whose params changed, so each rule sees only its own stage's keys.
    """
    return lambda wildcards: json.dumps(
        stage_params(config, wildcards.variant, stage), sort_keys=True
    )


@functools.cache
def package_imports(name):
    """The package modules that module ``name`` imports, at any depth of its code (lazy imports
    inside functions included), read from its source: their names (the last part of
    ``mixedplatoon.<layer>.<module>``; ``__init__`` for the package's own, its version). Each
    module is read once a parse: 28 rules ask for about 600 modules' imports."""
    tree = ast.parse(PACKAGE_MODULES[name].read_text())
    found = set()  # dotted paths mixedplatoon.<layer>.<module>
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
            found |= {f"{node.module}.{a.name}" for a in node.names}
    parts = (m.split(".") for m in found)
    names = {p[2] for p in parts if p[0] == "mixedplatoon" and len(p) == 3}
    if "mixedplatoon.__version__" in found:
        names.add("__init__")
    return frozenset(names & PACKAGE_MODULES.keys())


#: Module name -> its source file, in the layers' folders (a name is unique across them:
#: tests/test_layers.py).
PACKAGE_MODULES = {
    "__init__": Path(PACKAGE, "__init__.py"),
    **{p.stem: p for p in sorted(Path(PACKAGE).glob("*/*.py")) if p.stem != "__init__"},
}


def module_files(*names):
    """Source files of the package modules a rule runs and of everything they import,
    transitively: listed as inputs, so a code change reruns exactly the rules whose code it
    touches, and the list cannot drift from the imports."""
    seen, todo = set(), ["provenance", "config", *names]
    while todo:
        name = todo.pop()
        if name not in seen:
            seen.add(name)
            todo += sorted(package_imports(name) - seen)
    return [str(PACKAGE_MODULES[name]) for name in sorted(seen)]


def dataset_files():
    return [str(description_file(DATASET_DIR))] + [str(log_path(DATASET_DIR, i)) for i in LOG_IDS]


FIGURE_CAPTIONS = Path(workflow.basedir) / "workflow/report/figures"


def figure_caption(name):
    """The caption of a figure: ``<kind>.rst`` in FIGURE_CAPTIONS for the longest kind that
    starts its name (overlays, named ``..._gap_overlay``, have their own)."""
    kind = "closed_loop_gap_overlay" if name.endswith("_gap_overlay") else name
    stems = sorted((p.stem for p in Path(FIGURE_CAPTIONS).glob("*.rst")), key=len, reverse=True)
    match = next((stem for stem in stems if kind.startswith(stem)), None)
    return f"../report/figures/{match}.rst" if match else "../report/figure.rst"


def figure_outputs(names, category):
    """PNG (shown in the HTML report, per variant) and PDF outputs of figures ``names``."""
    outputs = []
    for name in names:
        png = report(
            V.figure(name, "png"),
            caption=figure_caption(name),
            category=category,
            subcategory="{variant}",
            labels={"figure": name},
        )
        outputs += [png, V.figure(name, "pdf")]
    return outputs


def table_output(path, category, caption="../report/table.rst"):
    """A CSV/JSON table output, also shown in the HTML report."""
    return report(
        path,
        caption=caption,
        category=category,
        subcategory="{variant}",
        labels={"table": path.rsplit("/", 1)[-1]},
    )


def run_layout(wildcards):
    """A job's stage folders: the variant's main run, or for a data split's job (one with a
    `split` wildcard) the split's, RESULTS/<v>/generalisation/<split>."""
    variant = RES.variant(wildcards.variant)
    return variant.split(wildcards.split) if hasattr(wildcards, "split") else variant


def folder_of(key, of="output"):
    """A params function: the folder of the rule's `key` output (or input; its first file), so
    a command's --out-dir, --fig-dir or --dataset is named by the files the rule declares."""

    def params(wildcards, input, output):
        files = (output if of == "output" else input)[key]
        return str(Path(files if isinstance(files, str) else files[0]).parent)

    return params


def rule_log(stage):
    return V.log(stage)


def rule_benchmark(stage):
    return V.benchmark(stage)


# Each rules file appends the final artifacts of its stage; rule `all` asks for all of them.
FINAL_TARGETS = []
