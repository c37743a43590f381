# Pipeline configuration. Validated against workflow/schemas/config.schema.yaml at start.
# Each variant is a set of overrides of `defaults`, stage by stage; every variant listed in
# `run_variants` runs, and every scenario runs for every variant and both controllers.

# --- raw data -------------------------------------------------------------------------------
# Path to the authors' G1.mat. Leave null to download it from raw_url. Either way the file is
# placed at data/raw/G1.mat and its sha256 must equal raw_sha256.
raw_mat: null
raw_url: https://github.com/CL2-UWaterloo/GP-MPC-of-Platooning/raw/6811f897403f1fe16d847abdb491bdf5e7155dcf/GP_training/G1.mat
raw_sha256: 630db2e3f957435eee62c32b7dab35e97feb4faa3eb5f36b26904814da8fae96

# The authors' two published closed-loop runs (../shared/data/published/README.md): a folder
# holding both files, or null to download them from their URLs. Either way they are placed at
# data/raw/published/<run>.mat and each sha256 must equal the pinned one.
published_dir: null
published_runs:
  nominal:
    file: nominal_q5_r20_60s.mat
    url: https://github.com/CL2-UWaterloo/GP-MPC-of-Platooning/raw/6811f897403f1fe16d847abdb491bdf5e7155dcf/SparseGP_ARX_simulation/ARX_simulation/q5_r20_60s.mat
    sha256: 93232f75bb44724e2e68902af78556267c8cb70309900f42c8a87335ed012491
  gpmpc:
    file: gpmpc_q5_r20_60s.mat
    url: https://github.com/CL2-UWaterloo/GP-MPC-of-Platooning/raw/6811f897403f1fe16d847abdb491bdf5e7155dcf/SparseGP_ARX_simulation/SparseGP_simulation/q5_r20_60s.mat
    sha256: dbeebe9b316c1678f3f4664f8b30094a54c77a7d44b0ac76b36ad882b8ac4f64

# The driver logs: data/raw/<name>/<S>_<driver>.csv plus dataset.json. source g1_mat converts
# G1.mat into that folder; source csv reads a folder you made (see README, "Your own data").
dataset:
  name: g1
  source: g1_mat
  train: [1_YN, 1_ZH, 2_ZH, 2_RZ, 3_ZH, 3_RZ]
  test: [1_RZ, 2_YN, 3_YN]          # the paper's Dataset 1, 2, 3
  # A plausible log (every reader refuses others, naming the row): the median interval between
  # samples at most max_median_s (a log in milliseconds is refused), no interval longer than
  # max_gap_samples medians (a pause would be interpolated over). Recorded in dataset.json.
  sample_limits: {max_median_s: 1.0, max_gap_samples: 5}

# Data splits (README, "Generalisation across drivers"), per dataset name: split -> the logs
# that train (TF fit on their profiles, GP on their residuals) and the logs that test. Only the
# selected dataset's splits run; `paper`, the dataset's own train/test above, always does
# (its rows are the main run's). Checked at start: every log must be one of the dataset's, and
# train and test disjoint and non-empty. What a split holds out is derived from the log ids.
splits:
  g1:
    lodo_YN: {train: [1_RZ, 1_ZH, 2_RZ, 2_ZH, 3_RZ, 3_ZH], test: [1_YN, 2_YN, 3_YN]}
    lodo_ZH: {train: [1_RZ, 1_YN, 2_RZ, 2_YN, 3_RZ, 3_YN], test: [1_ZH, 2_ZH, 3_ZH]}
    lodo_RZ: {train: [1_YN, 1_ZH, 2_YN, 2_ZH, 3_YN, 3_ZH], test: [1_RZ, 2_RZ, 3_RZ]}
    loso_1: {train: [2_RZ, 2_YN, 2_ZH, 3_RZ, 3_YN, 3_ZH], test: [1_RZ, 1_YN, 1_ZH]}
    loso_2: {train: [1_RZ, 1_YN, 1_ZH, 3_RZ, 3_YN, 3_ZH], test: [2_RZ, 2_YN, 2_ZH]}
    loso_3: {train: [1_RZ, 1_YN, 1_ZH, 2_RZ, 2_YN, 2_ZH], test: [3_RZ, 3_YN, 3_ZH]}
    # one driver's logs only: the plant GP of the Monte Carlo's other_driver human (issue 10),
    # whose controller has lodo_YN's models (the other two drivers')
    only_YN: {train: [1_YN, 2_YN, 3_YN], test: [1_RZ, 1_ZH, 2_RZ, 2_ZH, 3_RZ, 3_ZH]}
run_splits: null                    # null: every split of the dataset; or a list of their names

run_variants: [reference, consistent]

# --- run presets -----------------------------------------------------------------------------
# A preset is a set of overrides of this file, selected with `--config preset=<name>`; the
# command line's other --config values still win. Its results go to results/<name>/, beside
# the full run's. `smoke` runs every rule of the DAG on reduced settings (one variant, two
# splits, short timing, a few Monte Carlo runs) in a few minutes: for contributors and CI's
# first step. Its numbers are not the paper's: its checks report misses, by design.
preset: null
presets:
  smoke:
    run_variants: [reference]
    run_splits: [lodo_YN, only_YN]
    defaults:
      gp:
        exact:
          starts: [{lengthscale: 1.0, outputscale: 1.0, noise_variance: 0.1}]
          max_iterations: 30
        sparse: {restarts: 1, max_iterations: 40}
      car_following:                # one start each, a few evaluations (its fits are not the paper's)
        max_nfev: 8
        idm: {starts: [{v0_mps: 30.0, time_headway_s: 1.5, s0_m: 2.0, a_max_mps2: 1.0,
                        b_comf_mps2: 1.5}]}
        gipps: {starts: [{a_max_mps2: 1.5, b_mps2: 3.0, b_lead_mps2: 3.0, v_desired_mps: 30.0,
                          s0_m: 2.0}]}
      evaluate:
        timing: {calls: 100, warmup_calls: 10, rounds: 1}
      control:
        timing_repeats: 1
        benchmark:
          rebuilt_steps: 4
          cases: [{solver: daqp, rebuild: false}, {solver: ipopt, rebuild: true}]
        sensitivity:
          cases: [{label: as configured}, {label: ARX alone as the plant, plant: none}]
        scaling:
          n_av: [1, 2]
          horizons: [6, 10]
          scenario: {duration_s: 3.0}
      published:
        calibration: {starts: [[1.0, 0.1]]}
    scenarios:
      twenty_av_braking: {timing_repeats: 1, duration_s: 10.0}
      five_av_hard_braking: {duration_s: 10.0}
      wltc_class3: {timing_repeats: 1, duration_s: 120.0}   # the cycle's first 120 s
    monte_carlo:
      runs: smoke
      run_presets:
        smoke: {headline: 4, p_def_sweep: 2, humans: 2, scenarios: 2, batch_size: 4}
      scenarios: [stress_braking]
      p_def_sweep: [0.9, 0.95]

# --- stage parameters ------------------------------------------------------------------------
defaults:
  identify:
    model_dt_s: 0.25                # sample time of the ARX and the GP data (s)
    tf_source: fitted               # fitted: least squares on the mean profiles; reference: authors'
    profiles_from: all              # which logs make the driver-mean profiles: all | train
    scoring: pipeline               # ARX RMSE samples: pipeline (resampled) | published (see docs/models.md)
    reference_tf: {K: 1.0, Tz: 6.96, Tw: 4.76, gamma: 0.65, Td: 0.512}
    fit:
      bounds:
        K: [0.5, 1.5]
        Tz: [0.0, 20.0]
        Tw: [0.1, 20.0]
        gamma: [0.05, 2.0]
        Td: [0.0, 2.0]
      starts:                       # deterministic starts; the best fit is kept
        - {K: 1.0, Tz: 1.0, Tw: 2.0, gamma: 0.7, Td: 0.5}
        - {K: 1.0, Tz: 5.0, Tw: 5.0, gamma: 0.5, Td: 1.0}
        - {K: 1.0, Tz: 10.0, Tw: 8.0, gamma: 1.0, Td: 0.2}
  gp:                               # GP correction g(v_H[k-1], v_AV2[k-1]), eq. (3b)-(7)
    stride: 5                       # every 5th residual of the concatenated train logs (authors)
    scoring: pipeline               # residual samples: pipeline (resampled) | published (GP_training.m)
    min_points: 50                  # fewer training points are refused
    seed: 0                         # torch.manual_seed and the inducing-point restarts
    threads: 1                      # torch threads per training job
    check_points: 200               # random points of the export-vs-GPyTorch check
    exact:                          # GPyTorch ExactGP, maximum marginal likelihood
      hyperparameters: ml2          # ml2: ARD zero-mean, ML-II (eq. 5-7) | calibrated: published plant
      # starts and bounds: lengthscale in input standard deviations, outputscale and
      # noise_variance in target variances
      starts:                       # deterministic L-BFGS-B starts; the best is kept
        - {lengthscale: 1.0, outputscale: 1.0, noise_variance: 0.1}
        - {lengthscale: 0.2, outputscale: 1.0, noise_variance: 0.1}
        - {lengthscale: 5.0, outputscale: 1.0, noise_variance: 0.5}
      bounds:
        lengthscale: [1.0e-3, 1.0e+3]
        outputscale: [1.0e-4, 1.0e+3]
        noise_variance: [1.0e-6, 10.0]
      screen_stride: 4              # starts run on every 4th point, the best is refined on all
      max_iterations: 100           # per L-BFGS-B run
    sparse:                         # GPyTorch SGPR (InducingPointKernel)
      method: vfe                   # vfe: Titsias bound, GPyTorch's SGPR objective | fitc
      n_inducing: 20
      refit_hyperparameters: true   # false: keep the exact GP's (the authors' FITC recipe)
      restarts: 4                   # k-means++ initial inducing points; the best objective is kept
      max_iterations: 300           # per L-BFGS-B run
  car_following:                    # IDM and Gipps fitted on the training logs (issue 23)
    # G1's positions are one reference point per vehicle (spacing = p_av2 - p_hv, 40.00 m at
    # standstill in every log); the logs hold no length. Net gap = spacing - vehicle_length_m;
    # the smallest logged spacing (4.88 m, 3_RZ) bounds it.
    vehicle_length_m: 4.5           # the leader's length in the net gap (m)
    min_gap_m: 0.01                 # floor of the IDM's net gap (m; the formula is singular at 0)
    max_nfev: 100                   # function evaluations per least-squares start
    idm:
      dt_s: 0.1                     # ballistic step (s): the logs' own rate
      delta: 4.0                    # acceleration exponent, fixed (Treiber et al.)
      bounds:                       # boxes of the calibrated parameters (SI units)
        v0_mps: [10.0, 45.0]        # desired speed
        time_headway_s: [0.2, 3.0]  # T
        s0_m: [0.5, 15.0]           # jam distance
        a_max_mps2: [0.2, 5.0]      # maximum acceleration
        b_comf_mps2: [0.2, 6.0]     # comfortable deceleration
      starts:                       # deterministic starts; the lowest cost is kept
        - {v0_mps: 30.0, time_headway_s: 1.5, s0_m: 2.0, a_max_mps2: 1.0, b_comf_mps2: 1.5}
        - {v0_mps: 25.0, time_headway_s: 0.8, s0_m: 5.0, a_max_mps2: 2.0, b_comf_mps2: 3.0}
        - {v0_mps: 40.0, time_headway_s: 2.5, s0_m: 1.0, a_max_mps2: 0.5, b_comf_mps2: 0.8}
    gipps:
      tau_s: 0.5                    # reaction time = update step (s); the authors' TF delay is 0.512 s
      bounds:
        a_max_mps2: [0.2, 5.0]      # maximum acceleration
        b_mps2: [0.5, 8.0]          # the follower's most severe braking (> 0)
        b_lead_mps2: [0.5, 8.0]     # its estimate of the leader's
        v_desired_mps: [10.0, 45.0] # V
        s0_m: [0.5, 15.0]           # margin kept at standstill beyond the length
      starts:
        - {a_max_mps2: 1.5, b_mps2: 3.0, b_lead_mps2: 3.0, v_desired_mps: 30.0, s0_m: 2.0}
        - {a_max_mps2: 3.0, b_mps2: 5.0, b_lead_mps2: 4.0, v_desired_mps: 25.0, s0_m: 5.0}
  evaluate:                         # RMSE table, predictor timing, figures
    timing:
      points: [1, 7]                # 1 and N + 1 (control horizon N = 6)
      calls: 200                    # timed calls per model, size and path (a fixed number) ...
      warmup_calls: 5               # ... after this many untimed ones, in each round
      rounds: 4                     # calls spread over rounds of all models and sizes
      seed: 0                       # the random query points
      paths: [numpy, controller]    # numpy predict; the sparse GP as the GP-MPC runs it (JIT)
    band_sigma: 2.0                 # the figures' band: mean +- band_sigma * predictive std
    comparison_log: 3_YN            # test log of the sparse vs exact vs ARX figure
    scoring: pipeline               # RMSE samples: pipeline (resampled) | published (the authors')
  control:                          # nominal MPC and GP-MPC, eq. (17); the closed loop
    dt_s: 0.25                      # loop sample time T (s)
    horizon: 6                      # prediction horizon N (steps)
    q_ref: 5.0                      # Q1: lead AV velocity vs the reference
    q_follow: 5.0                   # Q2: each AV's velocity vs the AV ahead
    r_acc: 20.0                     # R: accelerations
    q_dv: 0.0                       # smoothing: weight of (v[i+1] - v[i])^2, every AV (eq. 17a: 0)
    r_da: 0.0                       # smoothing: weight of (a[i+1] - a[i])^2, every AV (eq. 17a: 0)
    a_min_mps2: -5.0
    a_max_mps2: 5.0
    v_min_mps: -35.0
    v_max_mps: 35.0
    gap_m: 20.0                     # Delta, eq. (17f, 17g)
    p_def: 0.95                     # chance-constraint probability, eq. (17g)
    slack_l1_weight: 1.0e+5         # exact penalty per metre of gap slack
    slack_l2_weight: 1.0            # per m^2: keeps the QP strictly convex in the slacks
    gp_spread: variance             # what the variance recursion adds: variance (eq. 12b) | std
    gp_include_noise: false         # spread of a new observation (true) or of the latent GP
    gp_plan_shift_steps: 1          # previous plan moved to the current time (1) or not (0)
    hv_velocity_delay_steps: 0      # the MPC sees the HV velocity this many steps late
    # The controller's HV predictor (issue 24; mixedplatoon.control.hv_predictor, docs/prediction_coverage.md):
    # paper (the ARX restarted from the measured HV history, the GP mean on top: the published
    # code's; nominal and gpmpc keep it), free_arx (the ARX run free from the start of the run on
    # the last AV's velocities, as the GP's training targets and the simulated humans, plus the
    # GP mean) or arx_measured (paper without the GP mean).
    hv_predictor: paper
    conformal:                      # control/conformal.json (rule calibrate_conformal)
      # the predictor whose errors are scored (the controller must run it): the sharpest
      # conformal bound at 0.95 on the training logs, measured (tables/prediction_coverage.csv,
      # mean q_j over j = 1..6): arx_measured 0.82 m, paper 3.70 m, free_arx 5.50 m
      # (consistent); 1.63, 2.53, 5.21 m (reference)
      predictor: arx_measured
      window_steps: 10              # one calibration score per 10 samples (2.5 s) of a log
      gamma: 0.0                    # adaptive conformal inference rate (0: static quantiles)
    reference_preview: false        # false: the current reference over the whole horizon
    plant_v_hv_min_mps: 0.0         # the simulated HV never reverses (null: no floor)
    arx_round_decimals: null        # round the loop's ARX coefficients (null: as identified)
    feasibility_tol: 1.0e-6         # bound tolerance of an accepted plan; slack reported above it
    warm_start: true                # start from the previous plan, shifted (not DAQP: no guess)
    jit_plan_function: true         # compile the plan's rollout + GP to C (falls back if it cannot)
    timing_repeats: 5               # runs of each closed loop; a step's time is its median over them
    # QP layout: condensed (accelerations + slacks, dense), sparse (stage-wise: states, inputs
    # and slacks per stage, the dynamics as equality constraints) or auto: sparse when
    # n_av * horizon >= auto_sparse_min_accelerations, else condensed. The crossover is measured
    # by the scaling stage (tables/scaling.csv, consistent variant, GP-MPC on recorded closed-loop
    # problems, median step of condensed/DAQP against sparse/dual active set, 2 shared cores):
    # condensed is 1.05-3.4x faster below 40 accelerations (2 AVs N = 6: 0.052 vs 0.175 ms;
    # 1 AV N = 30: 0.243 vs 0.255 ms), sparse 1.9-194x faster from 40 up (2 AVs N = 20: 0.437
    # vs 0.231 ms; 5 AVs N = 10: 0.82 vs 0.43 ms; 10 AVs N = 20: 49 vs 0.93 ms).
    formulation: auto
    auto_sparse_min_accelerations: 40
    solver: daqp                    # the condensed QP's solver (a qpsol plugin or ipopt); see benchmark_mpc_solvers
    sparse_solver: dual_active_set  # the sparse QP's solver; see the scaling stage
    solver_options:                 # CasADi options per solver (error_on_fail is set by the code)
      qpoases: {printLevel: none}
      # DAQP's default primal tolerance (1e-6) leaves plans up to 1e-5 off the exact optimum
      # (measured against qpOASES and PIQP on the scaling stage's 20-AV problems); 1e-9 costs
      # no measurable time
      daqp: {daqp: {primal_tol: 1.0e-9}}
      osqp: {warm_start_primal: true, warm_start_dual: true,
             osqp: {verbose: false, eps_abs: 1.0e-7, eps_rel: 1.0e-7, polish: true,
                    max_iter: 20000}}
      proxqp: {warm_start_primal: true, warm_start_dual: true,
               proxqp: {eps_abs: 1.0e-9, max_iter: 10000}}
      highs: {highs: {output_flag: false, log_to_console: false}}
      qrqp: {print_iter: false, print_header: false, print_info: false}
      hpipm: {inf: 1.0e+5, hpipm: {mode: robust}}  # |bounds| beyond 1e5 are none (1e8 stalls it)
      # PIQP: sparse LDL^T of the KKT system; the cost scaled (the slacks' 1e5 weight otherwise
      # leaves the plans 1e-4 off) and tolerances tight enough for plans within 1e-6 of DAQP's.
      # Its regularisation floor stays at the default 1e-10: 1e-8 saves 1-3 iterations on the
      # 20-AV problems but stops with dual residuals of 1e-6 and plans 3e-5 off (5 AVs, N = 6).
      piqp: {piqp: {preconditioner_scale_cost: true, eps_abs: 1.0e-10, eps_rel: 1.0e-11,
                    eps_duality_gap_abs: 1.0e-10, eps_duality_gap_rel: 1.0e-11, max_iter: 1000}}
      # The same settings for PIQP 0.7 through its own package (mixedplatoon.control.qp_native), at most
      # 200 iterations (the scaling stage's steps take a median 12-26), then retries while an
      # attempt stops without a solution: (1) a floor of 1e-10 (default 1e-13) under the
      # regularisation PIQP fine-tunes near the solution, tolerances 1e-9; (2) a relative
      # duality-gap tolerance of 1e-10 (1e-11 is at round-off where the objective is 1e4-1e5).
      # Measured on the stage's recorded problems and the 20-AV braking: with the default floor
      # alone the 20-AV braking stalls in its last seconds (dual residuals 1e-6..1e-3, 1-8
      # fallbacks a run); the 1e-10 floor alone fails 29 of 60 steps at 5 AVs N = 30 that the
      # default solves; at 50 AVs N = 30 the gap tolerance stalls 2-12 of 60 steps, solved by
      # (1) in the consistent and by (2) in the reference variant; a gap tolerance of 1e-10 for
      # every step leaves plans 3e-6 off the condensed QP's (5 AVs N = 6), so it is a retry.
      piqp_native: {preconditioner_scale_cost: true, eps_abs: 1.0e-10, eps_rel: 1.0e-11,
                    eps_duality_gap_abs: 1.0e-10, eps_duality_gap_rel: 1.0e-11, max_iter: 200,
                    kkt_solver: sparse_ldlt,
                    retry: [{reg_finetune_lower_limit: 1.0e-10, eps_abs: 1.0e-9, eps_rel: 1.0e-10,
                             eps_duality_gap_abs: 1.0e-9, eps_duality_gap_rel: 1.0e-10},
                            {eps_duality_gap_rel: 1.0e-10}]}
      # The dual active-set method (mixedplatoon.control.qp_active_set): the KKT matrix of the
      # equalities factorised once, a step adds the most violated constraint until none is
      # violated by more than tol (metres, m/s, m/s^2). The scaling stage's cells take a median
      # of 0-25 iterations a step (tables/scaling.csv); max_iter only stops a runaway solve.
      dual_active_set: {tol: 1.0e-9, max_iter: 2000}
      ipopt: {print_time: false, ipopt: {print_level: 0, sb: "yes", tol: 1.0e-9}}
    benchmark:                      # rule benchmark_mpc_solvers: per-step time of each solver
      scenario: emergency_braking
      controller: gpmpc
      rebuilt_steps: 40             # steps run when the solver is rebuilt every step (slow)
      published_ipopt_options:      # the published code's IPOPT settings, for the rebuilt case
        print_time: false
        ipopt: {print_level: 0, sb: "yes", tol: 1.0e-4, acceptable_tol: 1.0e-2, max_iter: 30,
                linear_solver: mumps, hessian_approximation: limited-memory}
      cases:                        # solver, and whether it is rebuilt at every step
        - {solver: qpoases, rebuild: false}
        - {solver: daqp, rebuild: false}
        - {solver: osqp, rebuild: false}
        - {solver: proxqp, rebuild: false}
        - {solver: highs, rebuild: false}
        - {solver: qrqp, rebuild: false}
        - {solver: hpipm, rebuild: false}
        - {solver: ipopt, rebuild: false}
        - {solver: ipopt, rebuild: true}
    sensitivity:                    # rule analyse_closed_loop_sensitivity: what moves the numbers
      scenario: emergency_braking
      timing_repeats: 1             # runs of each case's loop (its step times are not read)
      cases:                        # plant: exact | sparse | none; control: overrides of this block
        - {label: as configured}
        - {label: ARX as identified (not rounded), control: {arx_round_decimals: null}}
        - {label: ARX rounded to 4 decimals, control: {arx_round_decimals: 4}}
        - {label: HV velocity not delayed, control: {hv_velocity_delay_steps: 0}}
        - {label: plant GP length scales x2, plant_lengthscale_factor: 2.0}
        - {label: plant GP length scales x4, plant_lengthscale_factor: 4.0}
        - {label: plant GP length scales x8, plant_lengthscale_factor: 8.0}
        - {label: sparse GP as the plant, plant: sparse}
        - {label: ARX alone as the plant, plant: none}
        # issue 24: the HV predictor (docs/prediction_coverage.md), Gaussian tightening
        - {label: HV predictor arx_measured (the conformal record's), control: {hv_predictor: arx_measured}}
        - {label: HV predictor free_arx, control: {hv_predictor: free_arx}}
    scaling:                        # rule analyse_controller_scaling: step time vs n_av and N
      n_av: [1, 2, 5, 10, 20, 50]
      horizons: [6, 10, 20, 30]
      scenario:                     # a scenario entry without n_av: emergency braking at cruise
        duration_s: 15.0
        reference_mps: [[0.0, 20.0], [2.5, 10.0]]
        initial_gaps_m: 24.0
        initial_velocities_mps: 20.0
      record_with: {formulation: sparse, solver: dual_active_set}   # the closed loop whose problems are timed
      # formulation and solver; the first is the reference of max_accel_diff. Every case runs
      # in every cell up to its max_accelerations (n_av * N), on every machine; a case with
      # sample_above_accelerations times only sample_steps (its own, else the stage's) evenly
      # spaced problems of a cell with more accelerations than that. The dense condensed QP
      # takes 0.16 s a problem at 200 accelerations, 2 s at 600 (20 AVs, N = 30) and 1.1 s at
      # 500 (50 AVs, N = 10; DAQP's active set grows with the platoon): above 100 it solves one
      # problem of the cell, timed, and the sparse cases' plans are compared with it there.
      # Above 600 DAQP reaches its iteration limit (50 AVs: N = 20 failed after 29 s, N = 30
      # after 140 s), so it has no row there and those cells have no reference.
      cases:
        - {formulation: condensed, solver: daqp, max_accelerations: 600,
           sample_above_accelerations: 100, sample_steps: 1}
        - {formulation: sparse, solver: dual_active_set}
        - {formulation: sparse, solver: piqp_native}
        - {formulation: sparse, solver: piqp}    # CasADi's bundled PIQP, for comparison
        # (sparse + hpipm: measured 5-10x slower than piqp from 5 AVs up; add it back to see)
      sample_steps: 3
      # The plan function (rollout, checks, GP) is the same for every case; interpreted here so
      # the stage compiles nothing per cell (it adds the same few microseconds to each case).
      jit_plan_function: false
  published:                        # the authors' published runs: plant calibration, comparison
    enabled: false                  # run the calibration and the comparison for this variant
    scenario: emergency_braking     # the pipeline's run compared with the published runs
    parting_mps: 0.1                # the runs part at the first step an AV velocity differs more
    calibration:
      starts: [[1.0, 0.1], [3.0, 1.0]]    # (length scale m/s, sigma_n^2/sigma_f^2) starts
      ml2_starts: [[1.0, 0.1]]            # the ML-II fit of the same family, for comparison

variants:
  reference:                        # the published implementation's choices (REFERENCE.md sec. 2)
    identify:
      model_dt_s: 0.1
      tf_source: reference
      scoring: published            # the authors' samples and ARX start (REFERENCE.md sec. 3)
    gp:
      scoring: published            # the training set of GP_training.m (2152 points)
      exact:
        hyperparameters: calibrated # the plant recovered from the published runs (sec. 4)
      sparse:                       # the authors' recipe: FIC with the exact GP's (calibrated)
        method: fitc                # hyperparameters kept, only the 20 inducing points moved
        refit_hyperparameters: false
    evaluate:
      scoring: published
    published:
      enabled: true
    control:
      q_dv: 5.0                     # the published cost's extra smoothing terms
      r_da: 20.0
      gp_spread: std                # MATLAB predict's standard deviation, added as if a variance
      gp_include_noise: true        # ... of a new observation (noise included)
      gp_plan_shift_steps: 0        # previous plan's point i used at horizon index i
      hv_velocity_delay_steps: 1    # the published loop hands the MPC the previous HV velocity
      arx_round_decimals: 4         # the published code hard-codes the 4-decimal coefficients
  consistent:                       # the paper's equations with one clock (T = 0.25 s)
    identify:
      model_dt_s: 0.25
      tf_source: fitted

# --- closed-loop scenarios -------------------------------------------------------------------
# name -> n_av AVs followed by one HV. The lead AV's reference is one of reference_mps: [t_s, v]
# steps (each value from its time on), or reference_profile: {file, sha256, units} a pinned
# speed profile (CSV t_s and v_kmh or v_mps, relative to the project root, its sha256 checked
# whenever it is read; linear between the samples). Initial state: initial_positions_m (AV 1..n_av, then the HV) or
# initial_gaps_m (one value or n_av: AV-AV gaps, then the HV gap; AV 1 at 0 m), and
# initial_velocities_mps (one value or n_av + 1). Every scenario runs for every variant and
# both controllers.
scenarios:
  emergency_braking:                # the paper's case study (Sec. "Simulations")
    n_av: 2
    duration_s: 60.0
    reference_mps: [[0.0, 20.0], [30.0, 10.0]]
    initial_positions_m: [0.0, -24.0, -48.0]
    initial_velocities_mps: 0.0
  five_av_hard_braking:             # beyond the paper: 5 AVs, a harder drop (25 -> 5 m/s)
    n_av: 5
    duration_s: 60.0
    reference_mps: [[0.0, 25.0], [30.0, 5.0]]
    initial_gaps_m: 24.0
    initial_velocities_mps: 0.0
  twenty_av_braking:                # issue 14: 20 AVs (120 accelerations at N = 6: the sparse QP)
    n_av: 20
    duration_s: 60.0
    reference_mps: [[0.0, 20.0], [30.0, 10.0]]
    initial_gaps_m: 24.0
    initial_velocities_mps: 20.0
    timing_repeats: 3               # about 4.5 s a timing run here: 3, not 5 (control.timing_repeats)
  # Issue 23: the paper's case study with the HV simulated by SUMO (docs/sumo.md): SUMO's IDM
  # with the pooled fit of identify/car_following.json, and SUMO's Krauss model (sigma of
  # monte_carlo.humans.sumo_krauss, SUMO's --seed 0); the controllers still model the HV as ARX
  # (+ GP). Run one controller after the other (one SUMO simulation per process).
  emergency_braking_sumo_idm:
    n_av: 2
    duration_s: 60.0
    reference_mps: [[0.0, 20.0], [30.0, 10.0]]
    initial_positions_m: [0.0, -24.0, -48.0]
    initial_velocities_mps: 0.0
    human: sumo_idm
  emergency_braking_sumo_krauss:
    n_av: 2
    duration_s: 60.0
    reference_mps: [[0.0, 20.0], [30.0, 10.0]]
    initial_positions_m: [0.0, -24.0, -48.0]
    initial_velocities_mps: 0.0
    human: sumo_krauss
  # Issue 10's stress case: at 15 m/s the lead stops (reference 0 from t = 5 s) while the HV,
  # 23 m behind the last AV, drives 1 m/s faster. The HV does not stop (the plant's HV, ARX +
  # GP mean, keeps rolling), so the AVs are squeezed between the lead and the HV and the HV
  # gap constraint is active again and again. The nominal MPC predicts the HV with the ARX
  # alone, which the plant outruns by the GP's mean: with the deterministic plant its HV gap
  # falls to 19.23 m (reference) and 19.01 m (consistent); the GP-MPC keeps 21.41 m and
  # 20.84 m. At 20 m/s or with the HV 2 m/s faster, the HV overruns the platoon for both
  # controllers (the AVs run into v_max fleeing it), which tests nothing of the constraint.
  stress_braking:
    n_av: 2
    duration_s: 60.0
    reference_mps: [[0.0, 15.0], [5.0, 0.0]]
    initial_gaps_m: [22.0, 23.0]
    initial_velocities_mps: [15.0, 15.0, 16.0]
  # Issue 23: the lead follows the WLTC class 3b drive cycle (UN GTR No. 15; 1800 s at 1 Hz, up
  # to 131.3 km/h = 36.47 m/s; provenance in the file's header, docs/scenarios.md), linear
  # between its samples, from rest at emergency_braking's gaps. For 55.75 s of the extra-high
  # phase (t = 1668.25-1729 s) the reference is above control.v_max_mps (35 m/s): the MPC
  # bounds the lead at v_max there and the tracking cost counts the difference.
  wltc_class3:
    n_av: 2
    duration_s: 1800.0
    reference_profile:
      file: workflow/data/wltc_class3.csv
      sha256: 7d932227532d33ca7e648e463c932e49e6909b05d27d45ccbef697cfe4afd9be
      units: km/h
    initial_positions_m: [0.0, -24.0, -48.0]
    initial_velocities_mps: 0.0

# --- Monte Carlo safety (issue 10; README "Monte Carlo safety") ------------------------------
# Cells: per scenario, human and controller (contract.CONTROLLERS), one at headline.p_def (the
# nominal MPC has no p_def: its cells carry the one they are compared with); on the headline
# scenario with the headline human both GP-MPCs also run every p_def of p_def_sweep. A cell's
# runs are the seeds base_seed + 0 .. runs - 1, in batches of batch_size seeds (one job each).
# Run counts per cell role come from the preset `runs` names: `default` keeps the pipeline
# within 10 minutes on 2 cores; `full` (10,000 runs a cell) is meant for a cluster:
#   snakemake --config 'monte_carlo={runs: full}' --profile workflow/profiles/slurm ...
monte_carlo:
  runs: default
  run_presets:
    # scenario_runs: a scenario's own count for every cell (the 1800-s wltc_class3 runs few);
    # controllers: a controller's own count per role or per human (issue 24: the conformal
    # GP-MPC's residual_replay and other_driver cells on the headline scenario get 1000 runs, as
    # its gp_sample headline cell has)
    default: {headline: 1000, p_def_sweep: 200, humans: 200, scenarios: 100,
              scenario_runs: {wltc_class3: 4},
              controllers: {gpmpc_conformal: {residual_replay: 1000, other_driver: 1000}}}
    full: {headline: 10000, p_def_sweep: 10000, humans: 10000, scenarios: 10000,
           batch_size: 1000, scenario_runs: {wltc_class3: 1000}}
  batch_size: 500                   # seeds per job (a preset may set its own)
  base_seed: 0
  scenarios: [stress_braking, emergency_braking, wltc_class3]
  headline: {scenario: stress_braking, human: gp_sample, p_def: 0.95}
  p_def_sweep: [0.5, 0.8, 0.9, 0.95, 0.99]      # both GP-MPCs, headline scenario and human
  humans:                           # one entry each; every entry runs
    gp_sample:                      # ARX + the plant GP's mean + its predictive std x N(0, 1)
      # the predictive distribution the controller assumes: with the noise variance when
      # control.gp_include_noise (reference), the latent GP's alone when not (consistent);
      # true / false to choose
      include_noise: controller
      grid: &std_grid               # the exact GP's std, tabulated once, bilinear per step
        v_min_mps: -1.0             # box of both inputs (HV, last-AV velocity); outside: exact
        v_max_mps: 36.0
        points_per_lengthscale: 10  # grid spacing = each input's length scale / this
        check_points: 2000          # random points the interpolation error is measured on
        check_seed: 0
        max_abs_error_mps: 0.05     # a coarser table is refused
    residual_replay:                # ARX + blocks of the test logs' real residuals
      block_steps: 40               # consecutive residual samples per block (ARX samples)
    other_driver:                   # plant: split only_<driver>; controller: split lodo_<driver>
      drivers: {g1: YN}             # per dataset; a dataset without one does not run it
      include_noise: controller
      grid: *std_grid
    sumo_idm: {}                    # SUMO's IDM, the pooled fit of identify/car_following.json
    sumo_krauss:                    # SUMO's default Krauss model (accel 2.6, decel 4.5, tau 1)
      sigma: 0.5                    # driver imperfection, 0 .. 1 (SUMO's default 0.5)
      max_speed_mps: 36.0           # its maxSpeed (desired speed on the free road)

# --- SUMO as the simulated human (issue 23; docs/sumo.md) -------------------------------------
# The humans sumo_idm and sumo_krauss: the HV is a SUMO vehicle (libsumo in process), the last AV
# a SUMO vehicle put at the loop's gap ahead of it every step; one straight single-lane road
# per job; SUMO's step = control.dt_s, --seed = the run's seed, --step-method.ballistic.
sumo:
  road_length_m: 50000.0            # the road (netconvert); longer than any run drives
  speed_limit_mps: 50.0             # its speed limit, above every desired speed
  leader_length_m: 0.0              # taken off the loop's gap: the net gap SUMO's HV sees
  emergency_decel_mps2: 9.0         # the IDM HV's emergencyDecel (SUMO's default)
  check: {scenario: stress_braking, controller: gpmpc}   # the cross-check's AV trajectory
