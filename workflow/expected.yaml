# The paper's published numbers (REFERENCE.md section 1) and the bands the pipeline's artifacts
# must fall in. Read by `python -m mixedplatoon.report.checks` (rule check_artifacts) and by the
# summary (rule write_summary). Edit the bands here, nowhere else.
#
# A metric names one value (or one per row) of an artifact of a variant:
#   "<path under results/<variant>/>[col=value,...]:<column>"   CSV: rows where each col == value
#   "<path under results/<variant>/>:<key>.<key>.<index>"       JSON: a dotted key path
# "{name}" placeholders are filled from `for_each` (a list, or @test_logs / @scenarios from the
# config; @model_scenarios: the scenarios without a SUMO `human`); `except: {name: [values]}`
# leaves those values out. Band kinds: max / min (a number), target + rel_tol or abs_tol (a
# number or @paper.x.y), max_metric / min_metric (another metric, times `factor`), eq (a number).
# severity: fail (default) fails the gate (python -m mixedplatoon.checks --strict, which CI runs);
# warn is reported only. No band is an absolute time: a timing band is a ratio of two figures
# measured in the same job (GP-MPC over nominal step, one solver over another on the same
# problems, N = 30 over N = 6), or a figure in machine-speed kernels (mixedplatoon.core.speed_index:
# the figure divided by a fixed Python + numpy kernel's time, measured in the same job; the
# kernel takes 0.05 s on the machine the README's numbers come from, so 0.4 kernels is 20 ms
# there). Timing bands are warnings: the shared 2-core machine's noise moves even ratios.

paper:
  rmse:                              # m/s, Table "RMSE results"
    arx: {1_RZ: 1.9025, 2_YN: 1.5327, 3_YN: 2.2054, mean: 1.88}
    gp_arx: {1_RZ: 1.2007, 2_YN: 0.9815, 3_YN: 1.4713, mean: 1.21}
    sparse_gp_arx: {1_RZ: 1.4917, 2_YN: 1.2206, 3_YN: 1.5950, mean: 1.43}
  mean_rmse_improvement_over_arx: {gp_arx: 0.3564, sparse_gp_arx: 0.2394}  # the same table
  gp_seconds_per_call: {exact: 0.0037, sparse: 0.00021}   # MATLAB on a laptop
  tf: {K: 1.0, Tz: 6.96, Tw: 4.76, gamma: 0.65, Td: 0.512}
  arx_dt_100ms: {c: [-3.0227, 3.3543, -1.6329, 0.3014], b: [0.0063, -0.0303, 0.0495, -0.0254]}
  arx_dt_250ms: {c: [-2.2379, 1.5795, -0.3895, 0.0499], b: [-0.0093, 0.0400, 0.0048, -0.0335]}
  closed_loop:
    emergency_braking:
      nominal: {final_p_av1: 862.90, final_p_av2: 842.89, final_p_hv: 806.42, min_gap_hv: 20.05,
                mean_step_s: 0.2062, max_step_s: 0.2347, std_step_s: 0.065, control_cost: 51329}
      gpmpc: {final_p_av1: 864.92, final_p_av2: 843.72, final_p_hv: 814.60, min_gap_hv: 22.27,
              mean_step_s: 0.2186, max_step_s: 0.2391, std_step_s: 0.006, control_cost: 51805}

bands:
  # --- identify (issue 2) --------------------------------------------------------------------
  - name: reference ARX coefficient c{i} equals the published 0.1-s value to 4 decimals
    variants: [reference]
    for_each: {i: [0, 1, 2, 3]}
    metric: "identify/arx.json:c.{i}"
    target: "@paper.arx_dt_100ms.c.{i}"
    abs_tol: 0.00005
  - name: reference ARX coefficient b{i} equals the published 0.1-s value to 4 decimals
    variants: [reference]
    for_each: {i: [0, 1, 2, 3]}
    metric: "identify/arx.json:b.{i}"
    target: "@paper.arx_dt_100ms.b.{i}"
    abs_tol: 0.00005
  - name: reference free-running ARX RMSE on {log} within 3 % of the paper
    variants: [reference]
    for_each: {log: "@test_logs"}
    metric: "identify/arx_rmse.csv[dataset={log}]:rmse"
    target: "@paper.rmse.arx.{log}"
    rel_tol: 0.03
  - name: consistent ARX at the loop's 0.25 s
    variants: [consistent]
    metric: "identify/arx.json:dt"
    eq: 0.25
  - name: fitted TF fits the mean profiles no worse than the authors' values
    variants: [consistent]
    metric: "identify/tf.json:fit_rmse"
    max_metric: "identify/tf.json:reference_fit_rmse"

  # --- GP models (issue 3) -------------------------------------------------------------------
  - name: reference exact GP+ARX mean RMSE at most 1.25 m/s
    variants: [reference]
    metric: "tables/rmse.csv[model=gp_arx,dataset=mean]:rmse"
    max: 1.25
  - name: reference exact GP+ARX RMSE on {log} within 0.05 % of the paper (the recovered plant)
    variants: [reference]
    for_each: {log: "@test_logs"}
    metric: "tables/rmse.csv[model=gp_arx,dataset={log}]:rmse"
    target: "@paper.rmse.gp_arx.{log}"
    rel_tol: 0.0005
  - name: reference sparse GP+ARX mean RMSE at most the paper's 1.43 m/s
    variants: [reference]
    metric: "tables/rmse.csv[model=sparse_gp_arx,dataset=mean]:rmse"
    max: 1.43
  - name: consistent sparse GP+ARX mean RMSE within 10 % of the exact GP's
    variants: [consistent]
    metric: "tables/rmse.csv[model=sparse_gp_arx,dataset=mean]:rmse"
    max_metric: "tables/rmse.csv[model=gp_arx,dataset=mean]:rmse"
    factor: 1.10
  # The reference variant's sparse GP is the authors' recipe (FIC, hyperparameters kept): it
  # may trail its exact GP as far as the paper's does (1.43 / 1.21 = 1.18), no further.
  - name: reference sparse GP+ARX mean RMSE within the paper's sparse/exact ratio of the exact GP's
    variants: [reference]
    metric: "tables/rmse.csv[model=sparse_gp_arx,dataset=mean]:rmse"
    max_metric: "tables/rmse.csv[model=gp_arx,dataset=mean]:rmse"
    factor: 1.18
  - name: reference {model} beats the ARX on {log}
    variants: [reference]
    for_each: {log: "@test_logs", model: [gp_arx, sparse_gp_arx]}
    metric: "tables/rmse.csv[model={model},dataset={log}]:rmse"
    max_metric: "tables/rmse.csv[model=arx,dataset={log}]:rmse"
  - name: GP+ARX mean RMSE below the ARX's
    metric: "tables/rmse.csv[model=gp_arx,dataset=mean]:rmse"
    max_metric: "tables/rmse.csv[model=arx,dataset=mean]:rmse"
  # At the N + 1 = 7 points the controller evaluates per step: one point of the 20-point sparse
  # GP costs about as much numpy call overhead as arithmetic, so a one-point ratio measures
  # the interpreter, not the model (reported in the summary, not banded).
  - name: exact/sparse time ratio at the controller's N + 1 points at least the paper's 18x
    metric: "tables/gp_timing.csv[model=exact,points=7,path=numpy]:seconds_per_call"
    min_metric: "tables/gp_timing.csv[model=sparse,points=7,path=numpy]:seconds_per_call"
    factor: 18

  # --- car-following baselines (issue 23) -----------------------------------------------------
  # Sanity bands on the IDM and Gipps fitted on the logs: a broken fit or simulation is far
  # beyond them (measured on G1, both variants: IDM 1.76, Gipps 1.80, IDM+GP 1.07-1.10 m/s mean
  # RMSE; spacing RMSE 12 m on the test logs, 8.4 m pooled on the training logs).
  - name: "{model} mean RMSE at most 3 m/s (the ARX's: 1.9)"
    for_each: {model: [idm, gipps]}
    metric: "tables/rmse.csv[model={model},dataset=mean]:rmse"
    max: 3.0
  - name: IDM+GP mean RMSE below the IDM's (the GP correction helps the IDM too)
    metric: "tables/rmse.csv[model=idm_gp,dataset=mean]:rmse"
    max_metric: "tables/rmse.csv[model=idm,dataset=mean]:rmse"
  - name: pooled {model} fit's spacing RMSE on the training logs at most 15 m
    for_each: {model: [idm, gipps]}
    metric: "identify/car_following.json:fit.pooled.{model}.rmse_spacing_m"
    max: 15.0
  - name: "{model} spacing RMSE on the test logs at most 25 m"
    for_each: {model: [idm, gipps]}
    metric: "tables/spacing_rmse.csv[model={model},dataset=mean]:rmse_m"
    max: 25.0

  # --- closed loop (issue 4) -----------------------------------------------------------------
  - name: reference GP-MPC smallest HV gap above the nominal MPC's
    variants: [reference]
    metric: "tables/closed_loop.csv[scenario=emergency_braking,controller=gpmpc]:min_gap_hv"
    min_metric: "tables/closed_loop.csv[scenario=emergency_braking,controller=nominal]:min_gap_hv"
  # The final positions hinge on the simulated human (ARX + exact GP), not on the controller:
  # with the plant recovered from the published runs (issue 9) they land within 1 %.
  - name: reference {controller} {pos} within 1 % of the paper
    variants: [reference]
    for_each: {controller: [nominal, gpmpc], pos: [final_p_av1, final_p_av2, final_p_hv]}
    metric: "tables/closed_loop.csv[scenario=emergency_braking,controller={controller}]:{pos}"
    target: "@paper.closed_loop.emergency_braking.{controller}.{pos}"
    rel_tol: 0.01
  - name: reference nominal smallest HV gap within 0.5 m of the paper's
    variants: [reference]
    metric: "tables/closed_loop.csv[scenario=emergency_braking,controller=nominal]:min_gap_hv"
    target: "@paper.closed_loop.emergency_braking.nominal.min_gap_hv"
    abs_tol: 0.5
  - name: GP-MPC keeps the HV gap at least Delta - 0.05 m in {scenario}
    for_each: {scenario: "@model_scenarios"}
    except: {scenario: [wltc_class3]}
    metric: "tables/closed_loop.csv[scenario={scenario},controller=gpmpc]:min_gap_hv"
    min: 19.95
  # With a SUMO human (a scenario's `human` key) the GP-MPC's GP describes another driver than
  # the one behind it, so its promise does not cover the run: reported, not gated (docs/sumo.md).
  - name: GP-MPC's HV gap with a SUMO human in {scenario} (not the human its GP models)
    for_each: {scenario: [emergency_braking_sumo_idm, emergency_braking_sumo_krauss]}
    metric: "tables/closed_loop.csv[scenario={scenario},controller=gpmpc]:min_gap_hv"
    min: 19.95
    severity: warn
  # Issue 23's drive cycle: over 1800 s the simulated HV (ARX + GP mean, no spacing feedback)
  # drifts faster than the platoon may drive (it settles up to 1.2 m/s above an AV at the 35 m/s
  # bound) and runs through it: no controller keeps the HV gap there (docs/scenarios.md). Kept
  # as a warning, so the summary lists the miss each run; the solver must still never fail.
  - name: GP-MPC keeps the HV gap at least Delta - 0.05 m in wltc_class3
    metric: "tables/closed_loop.csv[scenario=wltc_class3,controller=gpmpc]:min_gap_hv"
    min: 19.95
    severity: warn
  - name: GP-MPC keeps every AV-AV gap at least Delta - 0.05 m in {scenario}
    for_each: {scenario: "@scenarios"}
    metric: "tables/closed_loop.csv[scenario={scenario},controller=gpmpc]:min_gap_av"
    min: 19.95
  - name: no failed solver steps for {controller} in {scenario}
    for_each: {scenario: "@scenarios", controller: [nominal, gpmpc]}
    metric: "tables/closed_loop.csv[scenario={scenario},controller={controller}]:failed_steps"
    eq: 0
  # A ratio of two step times is only fair when the runs went side by side (in lockstep): with a
  # SUMO human (one libsumo simulation per process) the controllers run one after the other.
  - name: GP-MPC mean step at most 1.10x the nominal MPC's in {scenario}
    for_each: {scenario: "@model_scenarios"}
    metric: "tables/closed_loop.csv[scenario={scenario},controller=gpmpc]:mean_step_s"
    max_metric: "tables/closed_loop.csv[scenario={scenario},controller=nominal]:mean_step_s"
    factor: 1.10
    severity: warn

  # --- generalisation across drivers (issue 11) ----------------------------------------------
  # Every split's rows at once (no split named, so any dataset's splits are covered). A split
  # where GP+ARX is no better than ARX is a finding the summary reports in words, not a miss:
  # these bands only catch a broken identification or GP (every row is also a contract item).
  - name: every split's free-running ARX RMSE at most 4.5 m/s on each test log
    metric: "tables/generalisation.csv[model=arx]:rmse"
    max: 4.5
  # 10 m/s, not 5: split only_YN (one driver's three logs, for the Monte Carlo's other_driver
  # plant) reaches 6.5 (reference GP+ARX) and 7.8 m/s (consistent sparse) on the other drivers'
  # logs, where the GP trained on YN alone does not transfer; a broken GP is far beyond either.
  - name: every split's {model} RMSE at most 10 m/s on each test log
    for_each: {model: [gp_arx, sparse_gp_arx, idm, gipps, idm_gp]}
    metric: "tables/generalisation.csv[model={model}]:rmse"
    max: 10.0

  # --- the authors' published runs (issue 9) -------------------------------------------------
  - name: plant GP recovered from the published runs (RMS error of the implied means)
    variants: [reference]
    metric: "published/plant_calibration.json:rms_mean_error_mps"
    max: 1.0e-6
  - name: plant calibration uses at least 450 implied means
    variants: [reference]
    metric: "published/plant_calibration.json:n_samples"
    min: 450
  - name: pipeline vs published HV velocity, RMS over the 240 steps, {controller}
    variants: [reference]
    for_each: {controller: [nominal, gpmpc]}
    metric: "tables/published_comparison.csv[controller={controller}]:rms_v_hv_mps"
    max: 1.2

  # --- controller scaling (issue 14) ---------------------------------------------------------
  # Rows compared with the condensed reference (on every recorded problem, or on the config's
  # fixed sample where the condensed QP is too slow to time on all: compared_steps): each
  # sparse solver's first accelerations equal the condensed QP's, and it fails no step. Both
  # deterministic on one machine; the plans' last digits differ between machines (their
  # floating-point kernels), so each band holds the solver's measured accuracy with margin:
  # the dual active set 1.1e-8 (CI), PIQP at its tolerances 5.9e-7 here and 1.22e-6 on a
  # machine 4x slower, so 1e-5.
  - name: sparse (dual_active_set) and condensed plans agree to 1e-6 on the recorded scaling problems
    metric: "tables/scaling.csv[status=ran,reference=condensed/daqp,formulation=sparse,solver=dual_active_set]:max_accel_diff"
    max: 1.0e-6
  - name: sparse (piqp_native) and condensed plans agree to 1e-5 on the recorded scaling problems
    metric: "tables/scaling.csv[status=ran,reference=condensed/daqp,formulation=sparse,solver=piqp_native]:max_accel_diff"
    max: 1.0e-5
  - name: the sparse QP ({solver}) fails no step of the scaling stage
    for_each: {solver: [dual_active_set, piqp_native]}
    metric: "tables/scaling.csv[status=ran,formulation=sparse,solver={solver}]:failed_steps"
    eq: 0
  # Issue 14's step-time targets for the sparse formulation's configured solver, the dual
  # active-set method, in both variants, in machine-speed kernels (20 ms and 5 ms on the
  # reference machine), and as ratios to PIQP on the same problems and to N = 6.
  - name: sparse GP-MPC median step at most 0.4 kernels (20 ms there) with 20 AVs and N = 30
    metric: "tables/scaling.csv[n_av=20,horizon=30,formulation=sparse,solver=dual_active_set]:median_step_kernels"
    max: 0.4
    severity: warn
  - name: sparse GP-MPC median step at most 0.1 kernels (5 ms there) with 10 AVs and N = 20
    metric: "tables/scaling.csv[n_av=10,horizon=20,formulation=sparse,solver=dual_active_set]:median_step_kernels"
    max: 0.1
    severity: warn
  - name: the dual active set at most half PIQP's median step with 20 AVs and N = 30
    metric: "tables/scaling.csv[n_av=20,horizon=30,formulation=sparse,solver=dual_active_set]:median_step_s"
    max_metric: "tables/scaling.csv[n_av=20,horizon=30,formulation=sparse,solver=piqp_native]:median_step_s"
    factor: 0.5
    severity: warn
  # N log N from N = 6 to 30 is a factor 5 ln 30 / ln 6 = 9.49.
  - name: sparse GP-MPC step grows no faster than N log N from N = 6 to 30 at 20 AVs
    metric: "tables/scaling.csv[n_av=20,horizon=30,formulation=sparse,solver=dual_active_set]:median_step_s"
    max_metric: "tables/scaling.csv[n_av=20,horizon=6,formulation=sparse,solver=dual_active_set]:median_step_s"
    factor: 9.49
    severity: warn
  # control.formulation auto picks the condensed QP below 40 accelerations: it must be the
  # faster one there (the paper's 2 AVs, N = 6).
  - name: the condensed QP is faster than the sparse one with 2 AVs and N = 6 (auto's choice)
    metric: "tables/scaling.csv[n_av=2,horizon=6,formulation=condensed,solver=daqp]:median_step_s"
    max_metric: "tables/scaling.csv[n_av=2,horizon=6,formulation=sparse,solver=dual_active_set]:median_step_s"
    severity: warn

  # --- Monte Carlo safety (issue 10) ---------------------------------------------------------
  # The stress scenario is one where the nominal MPC lets the HV gap fall below Delta: it must
  # do so in some run under every human, or the scenario tests nothing. Whether the GP-MPC is
  # safer, and whether it keeps its promise, is a finding the summary states in words; these
  # bands only ask that the p_def sweep be monotone within its intervals: a higher p_def, no
  # higher violation rate (its value at most the lower p_def's upper 95 % bound), no lower mean
  # cost (at least the lower p_def's lower 95 % bound).
  - name: stress scenario, the nominal MPC's HV gap falls below Delta in some run ({human})
    for_each: {human: [gp_sample, residual_replay, other_driver]}
    metric: "tables/safety.csv[scenario=stress_braking,controller=nominal,human={human}]:p_any_violation"
    min: 1.0e-9
  # The drive cycle (issue 23): no solver step fails over 1800 s under any random human.
  - name: no failed solver steps in the wltc_class3 Monte Carlo cells ({controller})
    for_each: {controller: [nominal, gpmpc]}
    metric: "tables/safety.csv[scenario=wltc_class3,controller={controller}]:failed_steps"
    eq: 0
  - name: p_def sweep, p_def 0.8 no more runs below Delta than p_def 0.5 (within its interval)
    metric: "tables/safety.csv[scenario=stress_braking,controller=gpmpc,human=gp_sample,p_def=0.8]:p_any_violation"
    max_metric: "tables/safety.csv[scenario=stress_braking,controller=gpmpc,human=gp_sample,p_def=0.5]:ci_high"
  - name: p_def sweep, p_def 0.8 no higher worst-step rate than p_def 0.5 (within its interval)
    metric: "tables/safety.csv[scenario=stress_braking,controller=gpmpc,human=gp_sample,p_def=0.8]:max_step_violation_rate"
    max_metric: "tables/safety.csv[scenario=stress_braking,controller=gpmpc,human=gp_sample,p_def=0.5]:max_step_ci_high"
  - name: p_def sweep, p_def 0.8 no lower mean cost than p_def 0.5 (within its interval)
    metric: "tables/safety.csv[scenario=stress_braking,controller=gpmpc,human=gp_sample,p_def=0.8]:mean_control_cost"
    min_metric: "tables/safety.csv[scenario=stress_braking,controller=gpmpc,human=gp_sample,p_def=0.5]:mean_control_cost_ci_low"
  - name: p_def sweep, p_def 0.9 no more runs below Delta than p_def 0.8 (within its interval)
    metric: "tables/safety.csv[scenario=stress_braking,controller=gpmpc,human=gp_sample,p_def=0.9]:p_any_violation"
    max_metric: "tables/safety.csv[scenario=stress_braking,controller=gpmpc,human=gp_sample,p_def=0.8]:ci_high"
  - name: p_def sweep, p_def 0.9 no higher worst-step rate than p_def 0.8 (within its interval)
    metric: "tables/safety.csv[scenario=stress_braking,controller=gpmpc,human=gp_sample,p_def=0.9]:max_step_violation_rate"
    max_metric: "tables/safety.csv[scenario=stress_braking,controller=gpmpc,human=gp_sample,p_def=0.8]:max_step_ci_high"
  - name: p_def sweep, p_def 0.9 no lower mean cost than p_def 0.8 (within its interval)
    metric: "tables/safety.csv[scenario=stress_braking,controller=gpmpc,human=gp_sample,p_def=0.9]:mean_control_cost"
    min_metric: "tables/safety.csv[scenario=stress_braking,controller=gpmpc,human=gp_sample,p_def=0.8]:mean_control_cost_ci_low"
  - name: p_def sweep, p_def 0.95 no more runs below Delta than p_def 0.9 (within its interval)
    metric: "tables/safety.csv[scenario=stress_braking,controller=gpmpc,human=gp_sample,p_def=0.95]:p_any_violation"
    max_metric: "tables/safety.csv[scenario=stress_braking,controller=gpmpc,human=gp_sample,p_def=0.9]:ci_high"
  - name: p_def sweep, p_def 0.95 no higher worst-step rate than p_def 0.9 (within its interval)
    metric: "tables/safety.csv[scenario=stress_braking,controller=gpmpc,human=gp_sample,p_def=0.95]:max_step_violation_rate"
    max_metric: "tables/safety.csv[scenario=stress_braking,controller=gpmpc,human=gp_sample,p_def=0.9]:max_step_ci_high"
  - name: p_def sweep, p_def 0.95 no lower mean cost than p_def 0.9 (within its interval)
    metric: "tables/safety.csv[scenario=stress_braking,controller=gpmpc,human=gp_sample,p_def=0.95]:mean_control_cost"
    min_metric: "tables/safety.csv[scenario=stress_braking,controller=gpmpc,human=gp_sample,p_def=0.9]:mean_control_cost_ci_low"
  - name: p_def sweep, p_def 0.99 no more runs below Delta than p_def 0.95 (within its interval)
    metric: "tables/safety.csv[scenario=stress_braking,controller=gpmpc,human=gp_sample,p_def=0.99]:p_any_violation"
    max_metric: "tables/safety.csv[scenario=stress_braking,controller=gpmpc,human=gp_sample,p_def=0.95]:ci_high"
  - name: p_def sweep, p_def 0.99 no higher worst-step rate than p_def 0.95 (within its interval)
    metric: "tables/safety.csv[scenario=stress_braking,controller=gpmpc,human=gp_sample,p_def=0.99]:max_step_violation_rate"
    max_metric: "tables/safety.csv[scenario=stress_braking,controller=gpmpc,human=gp_sample,p_def=0.95]:max_step_ci_high"
  - name: p_def sweep, p_def 0.99 no lower mean cost than p_def 0.95 (within its interval)
    metric: "tables/safety.csv[scenario=stress_braking,controller=gpmpc,human=gp_sample,p_def=0.99]:mean_control_cost"
    min_metric: "tables/safety.csv[scenario=stress_braking,controller=gpmpc,human=gp_sample,p_def=0.95]:mean_control_cost_ci_low"
  # Runs per kernel: runs/s times the job's speed-index kernel time (1.5 = 30 runs/s there).
  - name: Monte Carlo closed-loop runs per kernel, 2 AVs x 240 steps, gp_sample, both controllers
    metric: "safety/throughput.json:headline.min_runs_per_kernel"
    min: 1.5
    severity: warn

  # --- SUMO as the simulated human (issue 23; docs/sumo.md) ----------------------------------
  # SUMO's IDM and this project's IDM plant (the same parameters, the same ballistic scheme,
  # one IDM update per step) behind the same trajectory of the last AV: the HVs agree to
  # rounding (measured: 3e-13 m, 5e-14 m/s over the 240 steps of stress_braking). A band of
  # 1 micrometre (per m/s) leaves room for summation order, and none for a model difference.
  - name: SUMO's IDM HV agrees with this project's IDM plant (positions, m)
    metric: "sumo/check_idm.json:max_abs_position_error_m"
    max: 1.0e-6
  - name: SUMO's IDM HV agrees with this project's IDM plant (velocities, m/s)
    metric: "sumo/check_idm.json:max_abs_velocity_error_mps"
    max: 1.0e-6
