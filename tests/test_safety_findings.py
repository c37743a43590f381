"""The Monte Carlo's findings (``safety/findings.json``) from small hand-made safety tables."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from mixedplatoon.core.contract import SAFETY_COLUMNS
from mixedplatoon.core.layout import VariantLayout
from mixedplatoon.studies import safety_findings as sf


def row(controller="gpmpc", p_def="0.95", scenario="s", human="h", **values) -> dict:
    """One ``tables/safety.csv`` row: no run below Delta, cost 100 +- 1, unless ``values``."""
    base = {"scenario": scenario, "controller": controller, "human": human, "p_def": p_def,
            "runs": 100, "p_any_violation": 0.0, "ci_low": 0.0, "ci_high": 0.04,
            "max_step_violation_rate": 0.0, "max_step_ci_low": 0.0, "max_step_ci_high": 0.04,
            "mean_min_gap_hv": 25.0, "q05_min_gap_hv": 21.0, "mean_control_cost": 100.0,
            "failed_steps": 0, "worst_step": -1, "mean_violation_steps": 0.0,
            "mean_control_cost_ci_low": 99.0, "mean_control_cost_ci_high": 101.0,
            "min_min_gap_av": 20.0, "role": "headline", "first_seed": 0, "last_seed": 99,
            "feasible_runs": 100, "feasible_p_any_violation": 0.0, "feasible_ci_low": 0.0,
            "feasible_ci_high": 0.04, "feasible_max_step_violation_rate": 0.0,
            "feasible_max_step_ci_low": 0.0, "feasible_max_step_ci_high": 0.04,
            "p_infeasible": 0.0, "infeasible_ci_low": 0.0, "infeasible_ci_high": 0.04,
            "p_overran": 0.0}
    return base | values


def table(*rows: dict) -> pd.DataFrame:
    return pd.DataFrame(list(rows), columns=list(SAFETY_COLUMNS))


def one(**values):
    """One row as the itertuples record the findings read."""
    return next(table(row(**values)).itertuples())


def below(rate, low, high, **values) -> dict:
    """Runs ever below Delta: ``rate`` with its interval."""
    return {"p_any_violation": rate, "ci_low": low, "ci_high": high} | values


def worst(rate, low, high, step=7, **values) -> dict:
    """The worst step's share of runs below Delta: ``rate`` with its interval."""
    return {"max_step_violation_rate": rate, "max_step_ci_low": low, "max_step_ci_high": high,
            "worst_step": step} | values


@pytest.mark.parametrize(("gpmpc", "nominal", "verdict"), [
    (below(0.02, 0.01, 0.05), below(0.20, 0.15, 0.25), sf.SAFER),
    (below(0.20, 0.15, 0.25), below(0.02, 0.01, 0.05), sf.LESS_SAFE),
    (below(0.10, 0.05, 0.16), below(0.20, 0.15, 0.25), sf.OVERLAP),
    (below(0.10, 0.05, 0.15), below(0.20, 0.15, 0.25), sf.OVERLAP),  # touching intervals
    (below(0.0, 0.0, 0.036), below(0.0, 0.0, 0.036), sf.OVERLAP),
])
def test_the_gpmpc_is_safer_only_when_the_intervals_do_not_overlap(gpmpc, nominal, verdict):
    assert sf.compare(one(controller="nominal", **nominal), one(**gpmpc)) == verdict


@pytest.mark.parametrize(("values", "verdict", "any_step_above"), [
    ({}, sf.NONE_BELOW, False),
    (worst(0.03, 0.01, 0.07) | below(0.04, 0.02, 0.09), sf.WITHIN, False),
    (worst(0.05, 0.02, 0.10) | below(0.12, 0.07, 0.19), sf.WITHIN, True),
    # 1 - 0.75 is exact in binary: a rate (or interval bound) at the promise keeps it
    (worst(0.25, 0.18, 0.33, p_def="0.75") | below(0.25, 0.18, 0.33), sf.WITHIN, False),
    (worst(0.30, 0.25, 0.36, p_def="0.75") | below(0.3, 0.25, 0.36), sf.ABOVE_WITHIN_INTERVAL,
     True),
    (worst(0.07, 0.03, 0.13) | below(0.12, 0.07, 0.19), sf.ABOVE_WITHIN_INTERVAL, True),
    (worst(0.10, 0.06, 0.16) | below(0.12, 0.07, 0.19), sf.SIGNIFICANTLY_ABOVE, True),
])
def test_the_promise_is_the_worst_steps_rate_against_one_minus_p_def(values, verdict,
                                                                     any_step_above):
    promise = sf.promise(one(**values))
    promised = 1 - float(values.get("p_def", "0.95"))
    assert promise == {"promised_rate": pytest.approx(promised), "verdict": verdict,
                       "any_step_above": any_step_above}


def test_a_pair_finding_names_the_cell_and_the_cost_change():
    frame = table(row("nominal", mean_control_cost=100.0, **below(0.2, 0.15, 0.25)),
                  row("gpmpc", mean_control_cost=103.0, **below(0.02, 0.01, 0.05)))
    finding = sf.pair_finding(frame, "s", "h", "0.95")
    assert finding == {"scenario": "s", "human": "h", "p_def": "0.95", "comparison": sf.SAFER,
                       "promise": {"promised_rate": pytest.approx(0.05),
                                   "verdict": sf.NONE_BELOW, "any_step_above": False},
                       "cost_change": pytest.approx(0.03)}
    assert sf.pair_finding(frame, "s", "h", "0.9") is None
    assert sf.pair_finding(frame.iloc[1:], "s", "h", "0.95") is None  # no nominal cell


def sweep(*rows: dict) -> dict | None:
    return sf.sweep_finding(table(*rows), "s", "h")


def test_a_monotone_sweep_has_no_breaks_and_keeps_its_promises():
    finding = sweep(row(p_def="0.9", mean_control_cost=100.0, **below(0.08, 0.04, 0.15),
                        **worst(0.06, 0.02, 0.12)),
                    row(p_def="0.5", mean_control_cost=90.0, mean_control_cost_ci_low=89.0,
                        **below(0.20, 0.13, 0.29), **worst(0.10, 0.05, 0.18)),
                    row("nominal", p_def="0.9", **below(0.9, 0.8, 1.0)))
    assert finding == {"scenario": "s", "human": "h", "controller": "gpmpc",
                       "p_defs": ["0.5", "0.9"], "breaks": [],
                       "point_estimates_monotone": True, "kept": ["0.5", "0.9"],
                       "above_within_interval": [], "significantly_above": []}


def test_a_sweep_break_names_the_pair_and_what_broke():
    """p_def 0.9 against 0.5's intervals: more runs below, a worse worst step, a lower cost."""
    low = row(p_def="0.5", **below(0.10, 0.05, 0.18), **worst(0.05, 0.02, 0.11))
    high = row(p_def="0.9", mean_control_cost=95.0, **below(0.30, 0.21, 0.40),
               **worst(0.15, 0.11, 0.23))
    finding = sweep(low, high)
    assert finding["breaks"] == [{"p_def": "0.9", "lower_p_def": "0.5", "kind": kind}
                                 for kind in (sf.MORE_RUNS_BELOW, sf.WORST_STEP_ABOVE,
                                              sf.COSTS_LESS)]
    assert not finding["point_estimates_monotone"]
    assert (finding["kept"], finding["above_within_interval"], finding["significantly_above"]
            ) == (["0.5"], [], ["0.9"])


def test_a_rise_within_the_interval_is_no_break_but_the_point_estimates_are_not_monotone():
    """p_def 0.8 against 0.5: more runs below Delta and a lower cost, each within 0.5's
    interval; 0.5's worst step at exactly 1 - p_def keeps the promise."""
    finding = sweep(row(p_def="0.5", **below(0.10, 0.05, 0.18), **worst(0.5, 0.40, 0.60)),
                    row(p_def="0.8", mean_control_cost=99.5, **below(0.12, 0.07, 0.20),
                        **worst(0.22, 0.15, 0.31)))
    assert finding["breaks"] == [] and not finding["point_estimates_monotone"]
    assert (finding["kept"], finding["above_within_interval"], finding["significantly_above"]
            ) == (["0.5"], ["0.8"], [])


def test_equal_rates_are_monotone():
    finding = sweep(row(p_def="0.5", **below(0.1, 0.05, 0.18)),
                    row(p_def="0.9", **below(0.1, 0.05, 0.18)))
    assert finding["breaks"] == [] and finding["point_estimates_monotone"]


def test_one_p_def_is_no_sweep():
    assert sweep(row(p_def="0.95"), row("nominal")) is None


def test_findings_hold_the_headline_the_sweep_and_every_other_pair_in_table_order():
    frame = table(*(row(c, scenario=s, human=h) for s in ("a", "b") for h in ("x", "y")
                    for c in ("nominal", "gpmpc")),
                  row(p_def="0.5", scenario="a", human="x"), row(scenario="b", human="z"))
    found = sf.findings(frame, {"scenario": "a", "human": "x", "p_def": "0.95"})
    assert (found["headline"]["scenario"], found["headline"]["human"]) == ("a", "x")
    assert found["sweep"]["p_defs"] == ["0.5", "0.95"]
    # ("b", "z") has no nominal cell: no finding
    assert [(f["scenario"], f["human"]) for f in found["others"]] == [("a", "y"), ("b", "x"),
                                                                     ("b", "y")]
    assert sf.findings(frame, {"scenario": "c", "human": "x", "p_def": "0.95"})["headline"] is None


# --- the summary renders the findings, computing nothing -----------------------------------

CONFIG = {"monte_carlo": {"base_seed": 0, "runs": "small"}, "variants": {"v": {}},
          "defaults": {"control": {"gap_m": 20.0, "gp_spread": "std",
                                   "gp_include_noise": True}}}


def test_the_summary_says_the_findings_in_words(tmp_path):
    from mixedplatoon.core.provenance import write_json_atomic
    from mixedplatoon.report import report_findings

    frame = table(row("nominal", mean_control_cost=100.0, **below(0.2, 0.15, 0.25),
                      **worst(0.12, 0.08, 0.17)),
                  row(mean_control_cost=103.0, **below(0.02, 0.01, 0.05),
                      **worst(0.01, 0.0, 0.04, step=3)),
                  row(p_def="0.5", **below(0.30, 0.21, 0.40), **worst(0.15, 0.09, 0.23)),
                  row("nominal", human="r", **below(0.5, 0.4, 0.6)), row(human="r"))
    vdir = tmp_path / "v"
    (vdir / "tables").mkdir(parents=True)
    frame.to_csv(vdir / "tables/safety.csv", index=False)
    run = VariantLayout(vdir)
    assert "safety/findings.json is missing" in report_findings.safety_section(run, CONFIG)
    write_json_atomic(vdir / "safety/findings.json",
                      sf.findings(frame, {"scenario": "s", "human": "h", "p_def": "0.95"}))
    text = report_findings.safety_section(run, CONFIG)
    assert ("the GP-MPC is safer (the 95 % intervals do not overlap). The GP-MPC's worst step "
            "(sample 3) had 1.0 % [0.0 %, 4.0 %] of runs below Delta: within its promise of at "
            "most 1 - p_def = 5.0 % (counted per run, at any step, its share 2.0 % is at or "
            "below 1 - p_def); the nominal MPC's worst step had 12.0 %. The price: a mean "
            "control cost +3.0 % from the nominal MPC's (103.0000 vs 100.0000).") in text
    assert ("It is monotone within its intervals (a higher p_def, no higher violation rate, no "
            "lower mean cost), and so are the point estimates of the share below Delta. The "
            "worst step keeps 1 - p_def at p_def 0.5, 0.95; it is nowhere significantly above "
            "it.") in text
    assert ("- `s`, `r` (100 runs): below Delta 0.0 % [0.0 %, 4.0 %] (GP-MPC) vs 50.0 % "
            "[40.0 %, 60.0 %] (nominal): the GP-MPC is safer (the 95 % intervals do not "
            "overlap); no run of the GP-MPC fell below Delta: within its promise of at most "
            "5.0 %; cost +0.0 %;") in text


# --- issue 24: which controllers keep the promise, at what cost, and infeasibility ---------

def test_cost_ratio_of_paired_runs_with_its_delta_method_interval():
    reference = np.array([100.0, 110.0, 90.0, 105.0])
    ratio = sf.cost_ratio(1.2 * reference, reference)
    assert ratio["ratio"] == pytest.approx(1.2) and ratio["pairs"] == 4
    assert ratio["ci_low"] == pytest.approx(1.2) and ratio["ci_high"] == pytest.approx(1.2)
    cost = reference + np.array([30.0, 10.0, 20.0, 20.0])     # mean +20 on a mean of 101.25
    ratio = sf.cost_ratio(cost, reference)
    d = cost - ratio["ratio"] * reference
    se = np.std(d, ddof=1) / (2.0 * reference.mean())
    assert ratio["ratio"] == pytest.approx(121.25 / 101.25)
    assert ratio["ci_high"] - ratio["ratio"] == pytest.approx(1.959963984540054 * se)
    assert ratio["ci_low"] < ratio["ratio"] < ratio["ci_high"]
    with pytest.raises(ValueError, match="paired runs"):
        sf.cost_ratio(cost[:3], reference)


def test_findings_say_who_keeps_the_promise_at_what_cost_and_what_is_infeasibility():
    """One cell: the GP-MPC breaks the promise (worst step 21 %, interval above 5 %); the
    conformal GP-MPC keeps it (its lower bound at 4 %), costs 1.3x, and 40 of its 50 runs below
    Delta needed HV-gap slack; the nominal MPC breaks it, every violation feasible."""
    rows = table(
        row("nominal", **below(0.30, 0.27, 0.33), **worst(0.25, 0.22, 0.28),
            runs=1000, feasible_runs=1000, feasible_p_any_violation=0.30),
        row("gpmpc", **below(0.25, 0.22, 0.28), **worst(0.21, 0.18, 0.24), runs=1000,
            feasible_runs=900, feasible_p_any_violation=0.2),
        row("gpmpc_conformal", **below(0.05, 0.037, 0.065), **worst(0.052, 0.04, 0.068),
            runs=1000, feasible_runs=800, feasible_p_any_violation=0.0125,
            feasible_max_step_violation_rate=0.01, feasible_max_step_ci_low=0.004,
            p_infeasible=0.2, p_overran=0.01, mean_control_cost=130.0))
    ratios = {("s", "gpmpc_conformal", "h", "0.95"): {"ratio": 1.3, "ci_low": 1.25,
                                                      "ci_high": 1.35, "pairs": 1000}}
    cells = sf.findings(rows, {"scenario": "s", "human": "h", "p_def": "0.95"},
                        ratios)["cells"]
    assert len(cells) == 1
    cell = cells[0]
    assert cell["kept_by"] == ["gpmpc_conformal"] and cell["promised_rate"] == pytest.approx(0.05)
    conf, gp, nom = (cell["controllers"][c] for c in ("gpmpc_conformal", "gpmpc", "nominal"))
    assert conf["keeps_promise"] and not gp["keeps_promise"] and not nom["keeps_promise"]
    assert conf["cost_ratio_to_gpmpc"]["ratio"] == 1.3 and gp["cost_ratio_to_gpmpc"] is None
    assert nom["cost_ratio_to_gpmpc"] is None          # no paired ratio given
    assert conf["infeasible_share"] == pytest.approx(0.8)      # 1 - 10 / 50
    assert gp["infeasible_share"] == pytest.approx(1 - 180 / 250)
    assert nom["infeasible_share"] == pytest.approx(0.0)
    assert conf["feasible_max_step_violation_rate"] == 0.01 and conf["p_overran"] == 0.01
    from mixedplatoon.report.report_findings import safety_promise_line

    line = safety_promise_line(cell)        # the summary's words, computing nothing
    assert line.startswith("- `s`, `h`, p_def 0.95: the promise (worst step at most 5.0 %, "
                           "judged by the interval) is kept by conformal GP-MPC.")
    assert ("conformal GP-MPC worst step 5.2 % [4.0 %, 6.8 %], cost 1.300x the GP-MPC's "
            "[1.250, 1.350]; 80 % of its runs below Delta infeasible (infeasible runs 20.0 %, "
            "HV overran 1.0 %, feasible runs' worst step 1.0 %)") in line
    # no run below Delta: no share; a lower bound just above 1 - p_def breaks the promise
    quiet = sf.promise_cells(table(row("gpmpc_conformal"),
                                   row("gpmpc", **worst(0.08, 0.0501, 0.11))), {})[0]
    assert quiet["controllers"]["gpmpc_conformal"]["infeasible_share"] is None
    assert quiet["kept_by"] == ["gpmpc_conformal"]
