"""Data splits: a bad split is refused naming the split, the log and what was expected; what a
split holds out is derived from the log ids; the config's g1 splits are the leave-one-driver-out
and leave-one-scenario-out splits of its logs; a split's description reads back; the
generalisation table and the summary's section."""

from __future__ import annotations

import copy
import json

import pandas as pd
import pytest

from conftest import ROOT
from mixedplatoon.core.config import load_config, stage_params
from mixedplatoon.core.layout import VariantLayout
from mixedplatoon.data.logs import read_description
from mixedplatoon.data.splits import (
    PAPER,
    SplitError,
    configured_splits,
    held_out_of,
    leave_one_driver_out,
    leave_one_scenario_out,
    main,
    make_split,
    split_stage_params,
)
from mixedplatoon.report import checks, report_findings
from mixedplatoon.studies import generalisation

LOGS = [f"{s}_{d}" for s in "123" for d in ("YN", "ZH", "RZ")]


@pytest.fixture
def config() -> dict:
    return load_config(ROOT / "workflow/config.yaml")


# --- refused at start -------------------------------------------------------------------------

def test_unknown_log_is_refused_naming_split_log_and_the_dataset_logs():
    with pytest.raises(SplitError) as err:
        make_split("lodo_XX", ["1_YN"], ["4_XX"], LOGS, "config splits.g1")
    message = str(err.value)
    assert "config splits.g1" in message and "'lodo_XX'" in message
    assert "test log '4_XX' is not a log of the dataset" in message
    assert "expected one of 1_RZ, 1_YN" in message


def test_overlap_is_refused_naming_the_log():
    with pytest.raises(SplitError, match=r"split 'both': log '2_ZH' is in both train and test; "
                                         r"expected disjoint"):
        make_split("both", ["1_YN", "2_ZH"], ["2_ZH", "3_RZ"], LOGS, "config splits.g1")


def test_empty_train_is_refused():
    with pytest.raises(SplitError, match=r"split 'none': train is empty; expected at least one"):
        make_split("none", [], ["1_YN"], LOGS, "config splits.g1")


def test_empty_test_is_refused():
    with pytest.raises(SplitError, match=r"split 'none': test is empty"):
        make_split("none", ["1_YN"], [], LOGS, "config splits.g1")


def test_a_log_named_twice_is_refused():
    with pytest.raises(SplitError, match=r"train names log '1_YN' more than once"):
        make_split("twice", ["1_YN", "1_YN"], ["2_YN"], LOGS, "here")


def test_malformed_log_id_is_refused():
    with pytest.raises(SplitError, match=r"split 'bad': train: log id 'YN'"):
        make_split("bad", ["YN"], ["2_YN"], LOGS, "here")


def test_configured_split_with_a_missing_log_is_refused(config):
    config["splits"]["g1"]["lodo_YN"]["test"].append("4_YN")
    with pytest.raises(SplitError, match=r"config splits.g1: split 'lodo_YN': test log '4_YN'"):
        configured_splits(config)


def test_configured_split_with_empty_train_is_refused(config):
    config["splits"]["g1"]["loso_1"]["train"] = []
    with pytest.raises(SplitError, match=r"split 'loso_1': train is empty"):
        configured_splits(config)


def test_paper_is_reserved(config):
    config["splits"]["g1"][PAPER] = {"train": ["1_YN"], "test": ["2_YN"]}
    with pytest.raises(SplitError, match="'paper' is reserved"):
        configured_splits(config)


def test_run_splits_naming_an_undefined_split_is_refused(config):
    config["run_splits"] = ["lodo_YN", "lodo_AB"]
    with pytest.raises(SplitError, match=r"run_splits: split 'lodo_AB' is not defined for "
                                         r"dataset 'g1'"):
        configured_splits(config)


def test_another_dataset_gets_only_its_own_splits(config):
    config["dataset"] = {"name": "mystudy", "source": "csv", "train": ["1_A", "2_A", "1_B"],
                         "test": ["2_B"]}
    assert [s.name for s in configured_splits(config)] == [PAPER]
    config["splits"]["mystudy"] = {"lodo_A": {"train": ["1_B", "2_B"], "test": ["1_A", "2_A"]}}
    splits = configured_splits(config)
    assert [(s.name, s.held_out) for s in splits] == [(PAPER, "2_B"), ("lodo_A", "A")]


def test_another_dataset_with_a_g1_split_is_refused_naming_the_log(config):
    config["dataset"] = {"name": "mystudy", "source": "csv", "train": ["1_A"], "test": ["2_B"]}
    config["splits"]["mystudy"] = copy.deepcopy(config["splits"]["g1"])
    with pytest.raises(SplitError, match=r"config splits.mystudy: split 'lodo_YN': train log "
                                         r"'1_RZ' is not a log of the dataset; expected one "
                                         r"of 1_A, 2_B"):
        configured_splits(config)


# --- what the config holds ----------------------------------------------------------------------

def test_config_splits_are_the_lodo_and_loso_splits_of_g1(config):
    logs = sorted(set(config["dataset"]["train"]) | set(config["dataset"]["test"]))
    generated = {**leave_one_driver_out(logs), **leave_one_scenario_out(logs)}
    configured = {name: {k: sorted(v) for k, v in entry.items()}
                  for name, entry in config["splits"]["g1"].items()}
    # only_YN (the Monte Carlo's other_driver plant) is lodo_YN with train and test swapped
    only = configured.pop("only_YN")
    assert only == {"train": generated["lodo_YN"]["test"], "test": generated["lodo_YN"]["train"]}
    assert configured == generated
    assert set(generated) == {"lodo_YN", "lodo_ZH", "lodo_RZ", "loso_1", "loso_2", "loso_3"}


def test_configured_splits_paper_first_then_config_order(config):
    splits = configured_splits(config)
    assert [s.name for s in splits] == [PAPER, "lodo_YN", "lodo_ZH", "lodo_RZ", "loso_1",
                                        "loso_2", "loso_3", "only_YN"]
    paper = splits[0]
    assert paper.train == tuple(config["dataset"]["train"])
    assert paper.test == tuple(config["dataset"]["test"])
    config["run_splits"] = ["loso_2", PAPER, "lodo_RZ"]
    assert [s.name for s in configured_splits(config)] == [PAPER, "loso_2", "lodo_RZ"]


def test_held_out_is_the_driver_for_lodo_else_the_test_logs():
    lodo = leave_one_driver_out(LOGS)["lodo_ZH"]
    assert held_out_of(lodo["train"], lodo["test"], LOGS) == "ZH"
    loso = leave_one_scenario_out(LOGS)["loso_2"]
    assert held_out_of(loso["train"], loso["test"], LOGS) == "2_RZ 2_YN 2_ZH"
    # the paper's split: every test driver is also seen in training
    paper_train = ["1_YN", "1_ZH", "2_ZH", "2_RZ", "3_ZH", "3_RZ"]
    assert held_out_of(paper_train, ["1_RZ", "2_YN", "3_YN"], LOGS) == "1_RZ 2_YN 3_YN"
    # two drivers held out together
    assert held_out_of(["1_RZ", "2_RZ", "3_RZ"], [i for i in LOGS if "RZ" not in i],
                       LOGS) == "YN ZH"
    # a driver's logs only partly in test: not a held-out driver
    assert held_out_of(["1_YN", "2_ZH"], ["2_YN", "3_YN"], LOGS) == "2_YN 3_YN"
    assert held_out_of(["1_ZH"], ["2_YN", "3_YN"], LOGS) == "2_YN 3_YN"  # 1_YN in neither set


def test_split_stage_params_fit_on_train_and_compare_on_a_split_test_log(config):
    split = configured_splits(config)[1]
    identify = split_stage_params(stage_params(config, "consistent", "identify"), "identify",
                                  split)
    assert identify["profiles_from"] == "train"
    evaluate = split_stage_params(stage_params(config, "consistent", "evaluate"), "evaluate",
                                  split)
    assert evaluate["comparison_log"] == split.test[0]
    assert evaluate["timing"]["seed"] == stage_params(config, "consistent",
                                                      "evaluate")["timing"]["seed"]
    gp = stage_params(config, "reference", "gp")
    assert split_stage_params(gp, "gp", split) == gp


# --- the description a split's jobs read ----------------------------------------------------------

def _dataset(folder, logs=LOGS, train=tuple(LOGS[:6]), test=tuple(LOGS[6:])):
    folder.mkdir(parents=True)
    for log_id in logs:
        (folder / f"{log_id}.csv").write_text("t_s\n0\n")
    (folder / "dataset.json").write_text(json.dumps(
        {"name": "g1", "train": list(train), "test": list(test)}))
    return folder


def test_written_description_reads_back_as_the_split(tmp_path):
    folder = _dataset(tmp_path / "g1")
    split = leave_one_driver_out(LOGS)["lodo_RZ"]
    out = tmp_path / "results/generalisation/lodo_RZ/dataset.json"
    code = main(["write", "--dataset", str(folder), "--split",
                 json.dumps({"name": "lodo_RZ", **split}), "--out", str(out)])
    assert code == 0
    description = read_description(folder, out)
    assert description.train == tuple(split["train"]) and description.test == tuple(split["test"])
    written = json.loads(out.read_text())
    assert written["split"] == "lodo_RZ" and written["held_out"] == "RZ"
    assert (out.parent / "manifest.json").is_file()


def test_writing_a_split_of_logs_the_folder_lacks_is_refused(tmp_path, capsys):
    folder = _dataset(tmp_path / "g1", logs=["1_YN", "2_YN"], train=("1_YN",), test=("2_YN",))
    out = tmp_path / "dataset.json"
    code = main(["write", "--dataset", str(folder), "--split",
                 json.dumps({"name": "s", "train": ["1_YN"], "test": ["3_YN"]}),
                 "--out", str(out)])
    assert code == 2
    assert "test log '3_YN' is not a log of the dataset" in capsys.readouterr().err
    assert not out.exists()


# --- the collection and the summary -------------------------------------------------------------

def _rmse(test, arx=2.0, gp=1.5, sparse=1.6, idm=1.8, idm_gp=1.2):
    rows = [(m, d, base + 0.01 * i) for m, base in (("arx", arx), ("gp_arx", gp),
                                                     ("sparse_gp_arx", sparse), ("idm", idm),
                                                     ("gipps", 1.9), ("idm_gp", idm_gp))
            for i, d in enumerate([*test, "mean"])]
    return pd.DataFrame(rows, columns=["model", "dataset", "rmse"])


#: A small config of dataset and splits for the collection, the summary and the checks.
SMALL = {"dataset": {"name": "g1", "train": ["1_ZH", "2_ZH", "1_YN"], "test": ["2_YN"]},
         "splits": {"g1": {"lodo_YN": {"train": ["1_ZH", "2_ZH"], "test": ["1_YN", "2_YN"]}}},
         "run_variants": ["v"]}


def _collect(tmp_path, gp_lodo=1.5):
    splits = configured_splits(SMALL)
    paper = tmp_path / "v/tables/rmse.csv"
    paper.parent.mkdir(parents=True)
    _rmse(["2_YN"]).to_csv(paper, index=False)
    lodo = tmp_path / "v/generalisation/lodo_YN/tables/rmse.csv"
    lodo.parent.mkdir(parents=True)
    _rmse(["1_YN", "2_YN"], gp=gp_lodo).to_csv(lodo, index=False)
    outputs = generalisation.run([s.to_json() for s in splits], "g1", paper, "all",
                                 tmp_path / "v/generalisation",
                                 tmp_path / "v/tables/generalisation.csv", tmp_path / "v/figures")
    return tmp_path / "v", outputs


def test_collection_has_every_split_model_and_test_log(tmp_path):
    vdir, _ = _collect(tmp_path)
    table = pd.read_csv(vdir / "tables/generalisation.csv")
    assert list(table.columns) == list(generalisation.GENERALISATION_COLUMNS)
    assert len(table) == 6 * 2 + 6 * 3
    paper = table[table["split"] == PAPER]
    assert set(paper["profiles_from"]) == {"all"} and set(paper["held_out"]) == {"2_YN"}
    lodo = table[table["split"] == "lodo_YN"]
    assert set(lodo["held_out"]) == {"YN"} and set(lodo["profiles_from"]) == {"train"}
    assert set(lodo["dataset"]) == {"1_YN", "2_YN", "mean"}
    assert (vdir / "figures/generalisation_rmse.png").is_file()
    assert (vdir / "figures/generalisation_rmse.pdf").is_file()
    assert (vdir / "generalisation/manifest.json").is_file()


def test_collection_refuses_a_split_table_missing_a_test_log(tmp_path):
    path = tmp_path / "lodo/tables/rmse.csv"
    path.parent.mkdir(parents=True)
    _rmse(["1_YN"]).to_csv(path, index=False)
    split = make_split("lodo", ["1_ZH"], ["1_YN", "2_YN"], LOGS, "x").to_json()
    with pytest.raises(generalisation.GeneralisationError, match=r"split 'lodo'.*'2_YN'"):
        generalisation.split_rows(split, pd.read_csv(path), str(path), "train")


def test_summary_reports_improvement_and_says_where_the_gp_does_not_transfer(tmp_path):
    vdir, _ = _collect(tmp_path, gp_lodo=2.5)
    text = report_findings.generalisation_section(VariantLayout(vdir))
    assert "| `paper` (main run) | 2_YN | all |" in text
    assert "+24.9 %" in text  # paper: 1 - 1.51 / 2.01
    assert "-24.8 %" in text  # lodo_YN: 1 - 2.52 / 2.02
    assert "does not transfer in split `lodo_YN` (held out: YN): GP+ARX 2.5200 m/s is worse" in text
    assert "does not transfer in split `paper`" not in text


def test_summary_says_when_the_gp_transfers_everywhere(tmp_path):
    vdir, _ = _collect(tmp_path, gp_lodo=1.5)
    text = report_findings.generalisation_section(VariantLayout(vdir))
    assert "does not transfer" not in text
    assert "GP+ARX beats the ARX in every split" in text


def test_summary_counts_a_marginal_improvement_as_no_transfer(tmp_path):
    vdir, _ = _collect(tmp_path, gp_lodo=1.98)  # lodo: 1 - 1.99 / 2.02 = 1.5 %
    text = report_findings.generalisation_section(VariantLayout(vdir))
    assert "does not transfer in split `lodo_YN`" in text and "is within 5 % of" in text


#: The rows a table gets unless a test gives its own: the car-following models' (issue 23).
FOLLOWING = {"sparse_gp_arx": (1.5, 1.5), "idm": (1.8, 1.8), "gipps": (1.9, 1.9),
             "idm_gp": (1.2, 1.2)}


def _generalisation_table(mean_and_log: dict[str, dict[str, tuple[float, float]]],
                          held_out: dict[str, str] | None = None):
    """A ``tables/generalisation.csv``: per split, per model (mean RMSE, RMSE on test log x)."""
    held_out = held_out or {}
    rows = [(split, held_out.get(split, f"held {split}"), model, dataset, rmse, "train", "t")
            for split, models in mean_and_log.items()
            for model, values in (FOLLOWING | models).items()
            for dataset, rmse in zip(("mean", "x"), values)]
    return pd.DataFrame(rows, columns=list(generalisation.GENERALISATION_COLUMNS))


def test_findings_say_where_the_gp_transfers_and_where_a_test_log_is_worse():
    """a: 50 % better, but no better on log x (equal); b: 2.5 % better, within 5 %: no
    transfer; c: equal means, no better at all."""
    found = generalisation.findings(_generalisation_table({
        "a": {"arx": (2.0, 2.0), "gp_arx": (1.0, 2.0), "sparse_gp_arx": (1.5, 1.5)},
        "b": {"arx": (2.0, 2.0), "gp_arx": (1.95, 2.5), "sparse_gp_arx": (1.5, 1.5)},
        "c": {"arx": (2.0, 2.0), "gp_arx": (2.0, 1.0), "sparse_gp_arx": (2.5, 2.5)}}))
    assert [s["split"] for s in found["splits"]] == ["a", "b", "c"]
    assert found["splits"][0]["gp_arx_improvement"] == pytest.approx(0.5)
    assert found["splits"][2]["sparse_gp_arx_improvement"] == pytest.approx(-0.25)
    assert found["no_transfer"] == [{"split": "b", "worse": False}, {"split": "c", "worse": True}]
    # b's worse log is not repeated: the split does not transfer as a whole
    assert found["worse_logs"] == [{"split": "a", "dataset": "x", "gp_arx": 2.0, "arx": 2.0}]
    assert found["smallest_improvement"] == {"split": "c", "gp_arx_improvement": 0.0}
    assert json.loads(json.dumps(found)) == found


def test_car_following_findings_compare_the_corrections_and_the_transfer():
    """paper: the GP takes 40 % off the ARX, 50 % off the IDM; lodo_YN (a driver): IDM below
    the ARX; lodo_ZH: above it; loso_1 holds out a scenario (not a driver)."""
    table = _generalisation_table({
        "paper": {"arx": (2.0, 2.0), "gp_arx": (1.2, 1.2), "idm": (1.6, 1.6),
                  "idm_gp": (0.8, 0.8)},
        "lodo_YN": {"arx": (2.5, 2.5), "gp_arx": (1.5, 1.5), "idm": (2.0, 2.0),
                    "idm_gp": (1.5, 1.5)},
        "lodo_ZH": {"arx": (2.2, 2.2), "gp_arx": (1.5, 1.5), "idm": (2.4, 2.4)},
        "loso_1": {"arx": (3.0, 3.0), "gp_arx": (2.0, 2.0), "idm": (1.0, 1.0)}},
        held_out={"paper": "1_RZ 2_YN", "lodo_YN": "YN", "lodo_ZH": "ZH",
                  "loso_1": "1_RZ 1_YN 1_ZH"})
    found = generalisation.findings(table)["car_following"]
    paper = found["splits"][0]
    assert (paper["gain_on_arx"], paper["gain_on_idm"]) == pytest.approx((0.4, 0.5))
    assert found["correction"]["larger_on"] == "idm"
    assert found["correction"]["idm_gains_more_in"] == ["paper", "lodo_ZH"]   # 1.2 / 2.4
    transfer = found["transfer"]
    assert transfer["splits"] == ["lodo_YN", "lodo_ZH"]
    assert transfer["mean_rmse"] == pytest.approx({"arx": 2.35, "idm": 2.2})
    assert transfer["increase_over_paper"] == pytest.approx({"arx": 0.175, "idm": 0.375})
    assert transfer["idm_lower_in"] == ["lodo_YN"]
    assert transfer["idm_transfers_better"] is False
    assert json.loads(json.dumps(found)) == found


def test_the_collection_writes_its_findings_beside_the_manifest(tmp_path):
    vdir, outputs = _collect(tmp_path, gp_lodo=2.5)
    found = json.loads((vdir / "generalisation/findings.json").read_text())
    assert found["no_transfer"] == [{"split": "lodo_YN", "worse": True}]
    assert vdir / "generalisation/findings.json" in outputs
    manifest = json.loads((vdir / "generalisation/manifest.json").read_text())
    assert str(vdir / "generalisation/findings.json") in manifest["outputs"]


def _contract(vdir) -> list[str]:
    problems: list[str] = []
    checks.check_generalisation(VariantLayout(vdir), SMALL, problems)
    return problems


def test_checks_pass_a_complete_generalisation_table_and_name_what_is_missing(tmp_path):
    vdir, _ = _collect(tmp_path)
    for stage in ("identify", "gp", "evaluate"):
        (vdir / f"generalisation/lodo_YN/{stage}").mkdir(parents=True, exist_ok=True)
        (vdir / f"generalisation/lodo_YN/{stage}/manifest.json").write_text('{"outputs": []}')
    assert _contract(vdir) == []
    path = vdir / "tables/generalisation.csv"
    table = pd.read_csv(path)
    table.drop(index=table.index[(table["split"] == "lodo_YN") & (table["model"] == "gp_arx")
                                 & (table["dataset"] == "1_YN")]).to_csv(path, index=False)
    assert _contract(vdir) == [f"{path}: missing (split, model, dataset) rows "
                               "[('lodo_YN', 'gp_arx', '1_YN')] (1 in all)"]
    table.loc[table["split"] == PAPER, "rmse"] += 0.1
    table.to_csv(path, index=False)
    assert _contract(vdir) == [f"{path}: the 'paper' split's rows differ from "
                               f"{vdir / 'tables/rmse.csv'}"]
    (vdir / "generalisation/lodo_YN/gp/manifest.json").unlink()
    assert _contract(vdir)[-1] == f"{vdir / 'generalisation/lodo_YN/gp/manifest.json'}: missing"


def test_held_out_labels_of_the_figure():
    assert generalisation.held_out_label(PAPER, "1_RZ 2_YN") == "(main run)"
    assert generalisation.held_out_label("lodo_YN", "YN") == "driver YN"
    assert generalisation.held_out_label("two", "YN ZH") == "drivers YN ZH"
    assert generalisation.held_out_label("loso_2", "2_RZ 2_YN 2_ZH") == "scenario 2"
    assert generalisation.held_out_label("mixed", "1_RZ 2_YN") == "1_RZ 2_YN"


# --- one split's models: identify and gp in one process ------------------------------------------

def test_split_fit_job_writes_what_the_two_stage_commands_write(tmp_path, config):
    """The gp command with --identify-params (rule fit_split_models) runs the identify stage,
    then the gp stage, in one process; each stage's tables, models and manifest are those of
    its own command line, byte for byte where the content is the stage's."""
    from mixedplatoon.models import gp, identify
    from test_pipeline_identify import write_synthetic_dataset

    dataset = write_synthetic_dataset(tmp_path / "data/synthetic")
    split = make_split("lodo_B", ["1_A", "2_A", "3_A"], ["1_B", "2_B", "3_B"],
                       ["1_A", "2_A", "3_A", "1_B", "2_B", "3_B"], "test")
    params = {stage: split_stage_params(stage_params(config, "consistent", stage), stage, split)
              for stage in ("identify", "gp")}
    params["gp"]["exact"].update(starts=params["gp"]["exact"]["starts"][:1], max_iterations=20)
    params["gp"]["sparse"].update(restarts=1, max_iterations=30, n_inducing=8)
    params["gp"].update(stride=4, check_points=40)
    description = tmp_path / "split/dataset.json"
    assert main(["write", "--dataset", str(dataset), "--split", json.dumps(split.to_json()),
                 "--out", str(description)]) == 0
    common = ["--dataset", str(dataset), "--description", str(description)]
    joint, apart = tmp_path / "joint", tmp_path / "apart"
    assert gp.main([*common, "--identify-params", json.dumps(params["identify"]),
                    "--fig-dir", str(joint / "figures"), "--arx", str(joint / "identify/arx.json"),
                    "--params", json.dumps(params["gp"]), "--out-dir", str(joint / "gp")]) == 0
    assert identify.main([*common, "--params", json.dumps(params["identify"]),
                          "--out-dir", str(apart / "identify"),
                          "--fig-dir", str(apart / "figures")]) == 0
    assert gp.main([*common, "--arx", str(apart / "identify/arx.json"),
                    "--params", json.dumps(params["gp"]), "--out-dir", str(apart / "gp")]) == 0
    for name in ("identify/tf.json", "identify/arx.json", "identify/arx_rmse.csv",
                 "gp/exact.npz", "gp/sparse.npz", "gp/residuals.npz"):
        assert (joint / name).read_bytes() == (apart / name).read_bytes(), name
    for stage in ("identify", "gp"):
        manifest = json.loads((joint / stage / "manifest.json").read_text())
        assert manifest["stage"] == stage and manifest["params"] == params[stage]
        assert set(manifest["inputs"]) == {
            p.replace(str(apart), str(joint))
            for p in json.loads((apart / stage / "manifest.json").read_text())["inputs"]}
    assert (joint / "figures/identify_profiles.pdf").is_file()


def test_split_fit_job_needs_its_figure_folder_and_an_arx_json(tmp_path, capsys):
    from mixedplatoon.models import gp

    args = ["--dataset", str(tmp_path), "--params", "{}", "--out-dir", str(tmp_path / "gp")]
    with pytest.raises(SystemExit):
        gp.main([*args, "--arx", str(tmp_path / "arx.json"), "--identify-params", "{}"])
    assert "--identify-params and --fig-dir go together" in capsys.readouterr().err
    assert gp.main([*args, "--arx", str(tmp_path / "model.json"), "--identify-params", "{}",
                    "--fig-dir", str(tmp_path / "figures")]) == 2
    assert "expected the identify stage's arx.json" in capsys.readouterr().err
    assert not (tmp_path / "gp").exists()
