"""Stage ``published``, comparison: the pipeline's closed-loop runs beside the authors' runs.

Command line (Snakemake rule ``compare_published_runs``)::

    python -m mixedplatoon.studies.published_comparison --run-dir results/<v>/closed_loop/<scenario>
    \\
        --published nominal=data/raw/published/nominal.mat gpmpc=data/raw/published/gpmpc.mat \\
        --sha256 nominal=<hex> gpmpc=<hex> --params '<published json>' --dt-s 0.25 \\
        --out results/<v>/tables/published_comparison.csv --fig-dir results/<v>/figures \\
        --manifest-dir results/<v>/published_comparison

One row per controller: the final positions, the smallest HV gap and the control cost of both
runs (``published_<name>`` the authors'), and how far the runs are apart step by step: RMS of the
HV velocity over the 240 steps, RMS and largest absolute difference of AV 2's position over
the 241 states, and the first step at which an AV velocity differs by more than
``parting_mps``. The published control cost is the sum of the authors' per-step cost
(``mpc_cost``); the pipeline's is eq. (18) (:mod:`mixedplatoon.sim.metrics`). Figures
``published_vs_pipeline_<controller>``: velocities, positions and the HV gap, published dashed
over pipeline solid.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from mixedplatoon.core.artifacts import read_csv, read_json
from mixedplatoon.core.cli import stage_parser
from mixedplatoon.core.contract import PUBLISHED_COMPARED, PUBLISHED_COMPARISON_COLUMNS
from mixedplatoon.core.plotting import save_figure, subplots
from mixedplatoon.core.provenance import atomic_outputs, write_manifest
from mixedplatoon.studies.calibration import PublishedRun, read_published_run

#: The published runs have two AVs (AV 1, AV 2) and one HV.
N_AV = 2


def pipeline_states(frame: pd.DataFrame, final: dict) -> dict[str, np.ndarray]:
    """The pipeline run's states at k = 0 .. K (the trace's K steps and the final state)."""
    p_av = np.vstack([frame[[f"p_av{i + 1}" for i in range(N_AV)]].to_numpy(),
                      np.asarray(final["p_av"], dtype=np.float64)])
    v_av = np.vstack([frame[[f"v_av{i + 1}" for i in range(N_AV)]].to_numpy(),
                      np.asarray(final["v_av"], dtype=np.float64)])
    p_hv = np.append(frame["p_hv"].to_numpy(), float(final["p_hv"]))
    return {"p_av": p_av, "v_av": v_av, "p_hv": p_hv, "v_hv": frame["v_hv"].to_numpy()}


def compare(frame: pd.DataFrame, meta: dict, run: PublishedRun, controller: str,
            parting_mps: float, dt_s: float) -> dict:
    """One row of the comparison table (see the module docstring)."""
    ours = pipeline_states(frame, meta["final_state"])
    if ours["p_av"].shape != run.av_positions_m.shape:
        raise ValueError(f"{controller}: the pipeline run has {len(ours['p_av'])} states of "
                         f"{ours['p_av'].shape[1]} AVs, the published run "
                         f"{run.av_positions_m.shape}; expected the same scenario")
    summary = meta["summary"]
    row = {"controller": controller}
    published = {
        "final_p_av1": run.av_positions_m[-1, 0], "final_p_av2": run.av_positions_m[-1, 1],
        "final_p_hv": run.hv_positions_m[-1],
        "min_gap_hv": np.min(run.av_positions_m[:, 1] - run.hv_positions_m),
        "control_cost": np.sum(run.mpc_cost),
    }
    for name in PUBLISHED_COMPARED:
        row[name] = float(summary[name])
        row[f"published_{name}"] = float(published[name])
    dv_hv = ours["v_hv"] - run.hv_velocities_gp_mps
    dp_av2 = ours["p_av"][:, 1] - run.av_positions_m[:, 1]
    apart = np.flatnonzero(np.max(np.abs(ours["v_av"] - run.av_velocities_mps), axis=1)
                           > parting_mps)
    row.update(rms_v_hv_mps=float(np.sqrt(np.mean(dv_hv**2))),
               rms_p_av2_m=float(np.sqrt(np.mean(dp_av2**2))),
               max_abs_p_av2_m=float(np.max(np.abs(dp_av2))),
               first_parting_step=int(apart[0]) if apart.size else -1,
               first_parting_t_s=float(apart[0] * dt_s) if apart.size else np.nan)
    return row


def plot_comparison(frame: pd.DataFrame, meta: dict, run: PublishedRun, row: dict,
                    gap_m: float, stem) -> list[Path]:
    """Velocities, positions and the HV gap: published dashed over pipeline solid."""
    ours = pipeline_states(frame, meta["final_state"])
    t_states = np.arange(len(ours["p_hv"])) * float(meta["loop_dt_s"])
    t_steps = t_states[:-1]
    fig, axes = subplots(3, sharex=True)
    ax_v, ax_p, ax_g = axes[:, 0]
    for i in range(N_AV):
        ax_v.plot(t_states, ours["v_av"][:, i], f"C{i}", lw=1, label=f"AV {i + 1}")
        ax_v.plot(t_states, run.av_velocities_mps[:, i], f"C{i}--", lw=1)
        ax_p.plot(t_states, ours["p_av"][:, i], f"C{i}", lw=1, label=f"AV {i + 1}")
        ax_p.plot(t_states, run.av_positions_m[:, i], f"C{i}--", lw=1)
    ax_v.plot(t_steps, ours["v_hv"], "k", lw=1.2, label="HV (pipeline solid, published dashed)")
    ax_v.plot(t_steps, run.hv_velocities_gp_mps, "k--", lw=1.2)
    ax_p.plot(t_states, ours["p_hv"], "k", lw=1.2, label="HV")
    ax_p.plot(t_states, run.hv_positions_m, "k--", lw=1.2)
    ax_g.plot(t_states, ours["p_av"][:, 1] - ours["p_hv"], "k", lw=1.2,
              label=f"pipeline: min {row['min_gap_hv']:.2f} m")
    ax_g.plot(t_states, run.av_positions_m[:, 1] - run.hv_positions_m, "k--", lw=1.2,
              label=f"published: min {row['published_min_gap_hv']:.2f} m")
    ax_g.axhline(gap_m, color="r", ls=":", lw=1, label="Delta")
    if row["first_parting_step"] >= 0:
        for ax in axes[:, 0]:
            ax.axvline(row["first_parting_t_s"], color="0.6", lw=0.8)
    ax_v.set_ylabel("velocity (m/s)")
    ax_p.set_ylabel("position (m)")
    ax_g.set_ylabel("AV 2 - HV gap (m)")
    ax_g.set_xlabel("t (s)")
    ax_v.set_title(f"{row['controller']}: pipeline (solid) vs published (dashed); HV velocity "
                   f"RMS difference {row['rms_v_hv_mps']:.2f} m/s; grey line: first step an AV "
                   f"velocity differs by more than the threshold", fontsize=8)
    for ax in axes[:, 0]:
        ax.legend(fontsize=6, ncol=3)
        ax.grid(alpha=0.3)
    return save_figure(fig, stem)


def _pairs(values: list[str], what: str) -> dict[str, str]:
    out = {}
    for item in values:
        name, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"--{what} {item!r}: expected <controller>=<value>")
        out[name] = value
    return out


def main(argv: list[str] | None = None) -> int:
    parser = stage_parser(__spec__.name, __doc__)
    parser.add_argument("--run-dir", type=Path, required=True,
                        help="the pipeline's runs of the scenario (<controller>.csv, .json)")
    parser.add_argument("--published", nargs="+", required=True,
                        help="<controller>=<published run .mat>")
    parser.add_argument("--sha256", nargs="+", required=True, help="<controller>=<sha256>")
    parser.add_argument("--params", required=True, help="the published stage's parameters")
    parser.add_argument("--gap-m", type=float, required=True, help="Delta (m)")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--fig-dir", type=Path, required=True)
    parser.add_argument("--manifest-dir", type=Path, required=True)
    args = parser.parse_args(argv)
    try:
        params = json.loads(args.params)
        paths, checksums = _pairs(args.published, "published"), _pairs(args.sha256, "sha256")
        compared, inputs = {}, []          # everything read and checked before anything is written
        for controller, path in paths.items():
            run = read_published_run(path, checksums[controller])
            frame = read_csv(args.run_dir / f"{controller}.csv", "closed-loop trace",
                             "simulate_platoon", keep_default_na=False, na_values=[""])
            meta = read_json(args.run_dir / f"{controller}.json", "closed-loop run record",
                             "simulate_platoon", ["loop_dt_s"])
            row = compare(frame, meta, run, controller, float(params["parting_mps"]),
                          float(meta["loop_dt_s"]))
            compared[controller] = frame, meta, run, row
            inputs += [Path(path), args.run_dir / f"{controller}.csv",
                       args.run_dir / f"{controller}.json"]
    except (ValueError, FileNotFoundError, KeyError) as err:
        print(f"published_comparison: {err}", file=sys.stderr)
        return 2
    rows, outputs = [], []
    for controller, (frame, meta, run, row) in compared.items():
        rows.append(row)
        outputs += plot_comparison(frame, meta, run, row, args.gap_m,
                                   args.fig_dir / f"published_vs_pipeline_{controller}")
    table = pd.DataFrame(rows).reindex(columns=list(PUBLISHED_COMPARISON_COLUMNS))
    with atomic_outputs(args.out) as (tmp,):
        table.to_csv(tmp, index=False, float_format="%.6g")
    with pd.option_context("display.width", 250, "display.max_columns", 30):
        print(table.T.to_string(header=False))
    write_manifest(args.manifest_dir, "published_comparison", inputs, [args.out, *outputs],
                   params)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
