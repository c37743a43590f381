$schema: "https://json-schema.org/draft/2020-12/schema"
description: configuration of the mixed-platoon pipeline (workflow/config.yaml)
type: object
required: [raw_url, raw_sha256, dataset, splits, run_variants, defaults, variants]
properties:
  raw_mat:
    type: [string, "null"]
    description: path to G1.mat; null downloads raw_url
  raw_url: {type: string}
  raw_sha256: {type: string, pattern: "^[0-9a-f]{64}$"}
  published_dir:
    type: [string, "null"]
    description: folder holding the published runs' files; null downloads them
  published_runs:
    type: object
    required: [nominal, gpmpc]
    additionalProperties:
      type: object
      required: [file, url, sha256]
      properties:
        file: {type: string}
        url: {type: string}
        sha256: {type: string, pattern: "^[0-9a-f]{64}$"}
      additionalProperties: false
  dataset:
    type: object
    required: [name, source, train, test]
    properties:
      name: {type: string, pattern: "^[A-Za-z][A-Za-z0-9_]*$"}  # a plain identifier (a folder)
      source: {enum: [g1_mat, csv]}
      train: {type: array, minItems: 1, items: {type: string, pattern: "^[^_]+_.+$"}}
      test: {type: array, minItems: 1, items: {type: string, pattern: "^[^_]+_.+$"}}
      sample_limits:                # mixedplatoon.data.logs.SampleLimits: what a plausible log is
        type: object
        properties:
          max_median_s: {type: number, exclusiveMinimum: 0}
          max_gap_samples: {type: number, minimum: 1}
        additionalProperties: false
    additionalProperties: false
  splits:
    description: per dataset name, split name -> train and test log ids (mixedplatoon.data.splits)
    type: [object, "null"]
    propertyNames: {pattern: "^[A-Za-z0-9_.-]+$"}
    additionalProperties:
      type: [object, "null"]
      propertyNames: {pattern: "^[A-Za-z0-9_]+$"}
      additionalProperties:
        type: object
        required: [train, test]
        properties:
          train: {type: array, items: {type: string}}
          test: {type: array, items: {type: string}}
        additionalProperties: false
  run_splits:
    description: the splits of the dataset that run (null - all of them)
    type: [array, "null"]
    items: {type: string}
  run_variants:
    type: array
    minItems: 1
    items: {type: string}
  defaults:
    type: object
    required: [identify, gp, evaluate]
    properties:
      identify: {$ref: "#/$defs/identify"}
      gp: {$ref: "#/$defs/gp"}
      car_following: {$ref: "#/$defs/car_following"}
      evaluate: {$ref: "#/$defs/evaluate"}
      control: {$ref: "#/$defs/control"}
      published: {$ref: "#/$defs/published"}
  variants:
    type: object
    additionalProperties:
      type: object
      properties:
        identify: {type: object}
        gp: {type: object}
        car_following: {type: object}
        evaluate: {type: object}
        control: {type: object}
        published: {type: object}
      additionalProperties: false
  scenarios:
    type: object
    minProperties: 1
    propertyNames: {pattern: "^[A-Za-z0-9_]+$"}
    additionalProperties: {$ref: "#/$defs/scenario"}
  monte_carlo: {$ref: "#/$defs/monte_carlo"}
  sumo: {$ref: "#/$defs/sumo"}
  preset:
    description: a run preset of `presets` (e.g. smoke), merged into this config at start
    type: [string, "null"]
  presets:
    description: named overrides of this config; results of a preset go to results/<preset>/
    type: object
    propertyNames: {pattern: "^[A-Za-z0-9_]+$"}
    additionalProperties: {type: object}
additionalProperties: false
$defs:
  solver_name:                      # mixedplatoon.control.mpc_problem.SOLVERS
    enum: [qpoases, osqp, hpipm, daqp, proxqp, highs, qrqp, piqp, fatrop, ipopt, piqp_native,
           dual_active_set]
  monte_carlo:
    description: Monte Carlo safety (mixedplatoon.studies.monte_carlo; parse-time checks in monte_carlo.smk)
    type: object
    required: [runs, run_presets, batch_size, base_seed, scenarios, headline, p_def_sweep, humans]
    properties:
      runs: {type: string}
      run_presets:
        type: object
        minProperties: 1
        additionalProperties:
          type: object
          required: [headline, p_def_sweep, humans, scenarios]
          properties:
            headline: {type: integer, minimum: 1}
            p_def_sweep: {type: integer, minimum: 1}
            humans: {type: integer, minimum: 1}
            scenarios: {type: integer, minimum: 1}
            batch_size: {type: integer, minimum: 1}
            scenario_runs:
              description: per scenario, the runs of each of its cells (whatever their role)
              type: object
              additionalProperties: {type: integer, minimum: 1}
            controllers:
              description: per-controller run counts (controller -> role, or human of the headline scenario, -> runs)
              type: object
              propertyNames: {enum: [nominal, gpmpc, gpmpc_conformal]}
              additionalProperties:
                type: object
                additionalProperties: {type: integer, minimum: 1}
          additionalProperties: false
      batch_size: {type: integer, minimum: 1}
      base_seed: {type: integer, minimum: 0}
      scenarios: {type: array, minItems: 1, items: {type: string}}
      headline:
        type: object
        required: [scenario, human, p_def]
        properties:
          scenario: {type: string}
          human: {$ref: "#/$defs/mc_human_name"}
          p_def: {$ref: "#/$defs/mc_p_def"}
        additionalProperties: false
      p_def_sweep: {type: array, minItems: 1, items: {$ref: "#/$defs/mc_p_def"}}
      humans:
        type: object
        minProperties: 1
        propertyNames: {$ref: "#/$defs/mc_human_name"}
        properties:
          gp_sample:
            type: object
            required: [include_noise, grid]
            properties:
              include_noise: {enum: [controller, true, false]}
              grid: {$ref: "#/$defs/mc_std_grid"}
            additionalProperties: false
          residual_replay:
            type: object
            required: [block_steps]
            properties:
              block_steps: {type: integer, minimum: 1}
            additionalProperties: false
          other_driver:
            type: object
            required: [drivers, include_noise, grid]
            properties:
              drivers:
                description: per dataset name, the driver D (splits only_<D>, lodo_<D>)
                type: object
                additionalProperties: {type: string, pattern: "^[A-Za-z0-9]+$"}
              include_noise: {enum: [controller, true, false]}
              grid: {$ref: "#/$defs/mc_std_grid"}
            additionalProperties: false
          sumo_idm:
            description: SUMO's IDM with the pooled fit of identify/car_following.json
            type: object
            additionalProperties: false
          sumo_krauss:
            type: object
            required: [sigma, max_speed_mps]
            properties:
              sigma: {type: number, minimum: 0, maximum: 1}
              max_speed_mps: {type: number, exclusiveMinimum: 0}
            additionalProperties: false
    additionalProperties: false
  sumo:
    description: SUMO as the simulated human (mixedplatoon.sim.sumo_human; docs/sumo.md)
    type: object
    required: [road_length_m, speed_limit_mps, leader_length_m, emergency_decel_mps2, check]
    properties:
      road_length_m: {type: number, exclusiveMinimum: 100}
      speed_limit_mps: {type: number, exclusiveMinimum: 0}
      leader_length_m: {type: number, minimum: 0}
      emergency_decel_mps2: {type: number, exclusiveMinimum: 0}
      check:
        type: object
        required: [scenario, controller]
        properties:
          scenario: {type: string}
          controller: {enum: [nominal, gpmpc]}
        additionalProperties: false
    additionalProperties: false
  mc_human_name: {enum: [gp_sample, residual_replay, other_driver, sumo_idm, sumo_krauss]}
  mc_p_def:
    description: the chance constraint's probability; 0.5 (no tightening, the GP mean only) is allowed, as the controller allows it
    type: number
    minimum: 0.5
    exclusiveMaximum: 1
  mc_std_grid:
    type: object
    required: [v_min_mps, v_max_mps, points_per_lengthscale, check_points, check_seed,
               max_abs_error_mps]
    properties:
      v_min_mps: {type: number}
      v_max_mps: {type: number}
      points_per_lengthscale: {type: number, exclusiveMinimum: 0}
      check_points: {type: integer, minimum: 1}
      check_seed: {type: integer, minimum: 0}
      max_abs_error_mps: {type: number, exclusiveMinimum: 0}
    additionalProperties: false
  tf:
    type: object
    required: [K, Tz, Tw, gamma, Td]
    properties:
      K: {type: number}
      Tz: {type: number, minimum: 0}
      Tw: {type: number, exclusiveMinimum: 0}
      gamma: {type: number, exclusiveMinimum: 0}
      Td: {type: number, minimum: 0}
    additionalProperties: false
  identify:
    type: object
    required: [model_dt_s, tf_source, profiles_from, scoring, reference_tf, fit]
    properties:
      model_dt_s: {type: number, exclusiveMinimum: 0}
      tf_source: {enum: [fitted, reference]}
      profiles_from: {enum: [all, train]}
      scoring: {$ref: "#/$defs/scoring"}
      reference_tf: {$ref: "#/$defs/tf"}
      fit:
        type: object
        required: [bounds, starts]
        properties:
          bounds:
            type: object
            required: [K, Tz, Tw, gamma, Td]
            additionalProperties:
              type: array
              items: {type: number}
              minItems: 2
              maxItems: 2
          starts:
            type: array
            minItems: 1
            items: {$ref: "#/$defs/tf"}
    additionalProperties: false
  scoring:
    description: which samples score a model and train the GP (mixedplatoon.models.scoring)
    enum: [pipeline, published]
  gp_relative_pair:
    type: array
    items: {type: number, exclusiveMinimum: 0}
    minItems: 2
    maxItems: 2
  gp:
    type: object
    required: [stride, scoring, min_points, seed, threads, check_points, exact, sparse]
    properties:
      stride: {type: integer, minimum: 1}
      scoring: {$ref: "#/$defs/scoring"}
      min_points: {type: integer, minimum: 2}
      seed: {type: integer, minimum: 0}
      threads: {type: integer, minimum: 1}
      check_points: {type: integer, minimum: 1}
      exact:
        type: object
        required: [hyperparameters, starts, bounds, screen_stride, max_iterations]
        properties:
          hyperparameters: {enum: [ml2, calibrated]}
          starts:
            type: array
            minItems: 1
            items:
              type: object
              required: [lengthscale, outputscale, noise_variance]
              properties:
                lengthscale: {type: number, exclusiveMinimum: 0}
                outputscale: {type: number, exclusiveMinimum: 0}
                noise_variance: {type: number, exclusiveMinimum: 0}
              additionalProperties: false
          bounds:
            type: object
            required: [lengthscale, outputscale, noise_variance]
            properties:
              lengthscale: {$ref: "#/$defs/gp_relative_pair"}
              outputscale: {$ref: "#/$defs/gp_relative_pair"}
              noise_variance: {$ref: "#/$defs/gp_relative_pair"}
            additionalProperties: false
          screen_stride: {type: integer, minimum: 1}
          max_iterations: {type: integer, minimum: 1}
        additionalProperties: false
      sparse:
        type: object
        required: [method, n_inducing, refit_hyperparameters, restarts, max_iterations]
        properties:
          method: {enum: [vfe, fitc]}
          n_inducing: {type: integer, minimum: 1}
          refit_hyperparameters: {type: boolean}
          restarts: {type: integer, minimum: 1}
          max_iterations: {type: integer, minimum: 1}
        additionalProperties: false
    additionalProperties: false
  cf_box: {type: array, minItems: 2, maxItems: 2, items: {type: number}}
  car_following:                    # mixedplatoon.models.car_following_fit.CarFollowingSettings
    type: object
    required: [vehicle_length_m, min_gap_m, max_nfev, idm, gipps]
    properties:
      vehicle_length_m: {type: number, exclusiveMinimum: 0}
      min_gap_m: {type: number, exclusiveMinimum: 0}
      max_nfev: {type: integer, minimum: 1}
      idm:
        type: object
        required: [dt_s, delta, bounds, starts]
        properties:
          dt_s: {type: number, exclusiveMinimum: 0}
          delta: {type: number, exclusiveMinimum: 0}
          bounds:
            type: object
            required: [v0_mps, time_headway_s, s0_m, a_max_mps2, b_comf_mps2]
            additionalProperties: {$ref: "#/$defs/cf_box"}
          starts: {type: array, minItems: 1, items: {type: object, additionalProperties: {type: number}}}
        additionalProperties: false
      gipps:
        type: object
        required: [tau_s, bounds, starts]
        properties:
          tau_s: {type: number, exclusiveMinimum: 0}
          bounds:
            type: object
            required: [a_max_mps2, b_mps2, b_lead_mps2, v_desired_mps, s0_m]
            additionalProperties: {$ref: "#/$defs/cf_box"}
          starts: {type: array, minItems: 1, items: {type: object, additionalProperties: {type: number}}}
        additionalProperties: false
    additionalProperties: false
  evaluate:
    type: object
    required: [timing, band_sigma, comparison_log, scoring]
    properties:
      scoring: {$ref: "#/$defs/scoring"}
      timing:
        type: object
        required: [points, calls, warmup_calls, rounds, seed, paths]
        properties:
          points: {type: array, minItems: 1, items: {type: integer, minimum: 1}}
          calls: {type: integer, minimum: 1}
          warmup_calls: {type: integer, minimum: 0}
          rounds: {type: integer, minimum: 1}
          seed: {type: integer, minimum: 0}
          paths:                    # mixedplatoon.models.evaluate.TIMING_PATHS
            type: array
            minItems: 1
            uniqueItems: true
            items: {enum: [numpy, controller]}
        additionalProperties: false
      band_sigma: {type: number, exclusiveMinimum: 0}
      comparison_log: {type: string}
    additionalProperties: false
  control:
    type: object
    required: [dt_s, horizon, q_ref, q_follow, r_acc, q_dv, r_da, a_min_mps2, a_max_mps2,
               v_min_mps, v_max_mps, gap_m, p_def, slack_l1_weight, slack_l2_weight, gp_spread,
               gp_include_noise, gp_plan_shift_steps, hv_velocity_delay_steps, reference_preview,
               plant_v_hv_min_mps, arx_round_decimals, feasibility_tol, warm_start,
               jit_plan_function, timing_repeats, formulation, solver, solver_options, benchmark,
               sensitivity, sparse_solver, auto_sparse_min_accelerations, scaling,
               hv_predictor, conformal]
    properties:
      dt_s: {type: number, exclusiveMinimum: 0}
      horizon: {type: integer, minimum: 2}
      q_ref: {type: number, minimum: 0}
      q_follow: {type: number, minimum: 0}
      r_acc: {type: number, exclusiveMinimum: 0}
      q_dv: {type: number, minimum: 0}
      r_da: {type: number, minimum: 0}
      a_min_mps2: {type: number, exclusiveMaximum: 0}
      a_max_mps2: {type: number, exclusiveMinimum: 0}
      v_min_mps: {type: number}
      v_max_mps: {type: number}
      gap_m: {type: number, minimum: 0}
      p_def: {type: number, minimum: 0.5, exclusiveMaximum: 1}
      slack_l1_weight: {type: number, exclusiveMinimum: 0}
      slack_l2_weight: {type: number, minimum: 0}
      gp_spread: {enum: [variance, std]}
      gp_include_noise: {type: boolean}
      gp_plan_shift_steps: {enum: [0, 1]}
      hv_velocity_delay_steps: {type: integer, minimum: 0}
      hv_predictor: {enum: [paper, free_arx, arx_measured]}
      conformal:
        type: object
        required: [predictor, window_steps, gamma]
        properties:
          predictor: {enum: [paper, free_arx, arx_measured]}
          window_steps: {type: integer, minimum: 1}
          gamma: {type: number, minimum: 0, exclusiveMaximum: 1}
        additionalProperties: false
      reference_preview: {type: boolean}
      plant_v_hv_min_mps: {type: [number, "null"]}
      arx_round_decimals: {type: [integer, "null"], minimum: 0}
      feasibility_tol: {type: number, exclusiveMinimum: 0}
      warm_start: {type: boolean}
      jit_plan_function: {type: boolean}
      timing_repeats: {type: integer, minimum: 1}
      formulation: {enum: [condensed, sparse, auto]}
      solver: {$ref: "#/$defs/solver_name"}
      sparse_solver: {$ref: "#/$defs/solver_name"}
      auto_sparse_min_accelerations: {type: integer, minimum: 1}
      scaling:
        type: object
        required: [n_av, horizons, scenario, record_with, cases, jit_plan_function,
                   sample_steps]
        properties:
          n_av: {type: array, minItems: 1, items: {type: integer, minimum: 1}}
          horizons: {type: array, minItems: 1, items: {type: integer, minimum: 2}}
          scenario: {type: object}
          record_with: {$ref: "#/$defs/scaling_case"}
          cases: {type: array, minItems: 1, items: {$ref: "#/$defs/scaling_case"}}
          jit_plan_function: {type: boolean}
          sample_steps: {type: integer, minimum: 1}
        additionalProperties: false
      solver_options:
        type: object
        additionalProperties: {type: object}
      benchmark:
        type: object
        required: [scenario, controller, rebuilt_steps, published_ipopt_options, cases]
        properties:
          scenario: {type: string}
          controller: {enum: [nominal, gpmpc]}
          rebuilt_steps: {type: integer, minimum: 1}
          published_ipopt_options: {type: object}
          cases:
            type: array
            minItems: 1
            items:
              type: object
              required: [solver, rebuild]
              properties:
                solver: {$ref: "#/$defs/solver_name"}
                rebuild: {type: boolean}
              additionalProperties: false
        additionalProperties: false
      sensitivity:
        type: object
        required: [scenario, timing_repeats, cases]
        properties:
          scenario: {type: string}
          timing_repeats: {type: integer, minimum: 1}
          cases:
            type: array
            minItems: 1
            items:
              type: object
              required: [label]
              properties:
                label: {type: string}
                plant: {enum: [exact, sparse, none]}
                plant_lengthscale_factor: {type: number, exclusiveMinimum: 0}
                control: {type: object}
              additionalProperties: false
        additionalProperties: false
    additionalProperties: false
  scaling_case:
    type: object
    required: [formulation, solver]
    properties:
      formulation: {enum: [condensed, sparse]}
      solver: {$ref: "#/$defs/solver_name"}
      max_accelerations: {type: integer, minimum: 1}   # no row in a larger cell (n_av * N)
      sample_above_accelerations: {type: integer, minimum: 1}
      sample_steps: {type: integer, minimum: 1}
    additionalProperties: false
  scenario:
    type: object
    required: [n_av, duration_s]
    properties:
      n_av: {type: integer, minimum: 1}
      duration_s: {type: number, exclusiveMinimum: 0}
      reference_mps:
        type: array
        minItems: 1
        items: {type: array, items: {type: number}, minItems: 2, maxItems: 2}
      reference_profile:
        description: a pinned speed profile (mixedplatoon.data.profiles), linear between samples
        type: object
        required: [file, sha256, units]
        properties:
          file: {type: string, minLength: 1}
          sha256: {type: string, pattern: "^[0-9a-fA-F]{64}$"}
          units: {enum: [km/h, m/s]}
        additionalProperties: false
      initial_positions_m: {type: array, items: {type: number}, minItems: 2}
      initial_gaps_m:
        oneOf:
          - {type: number}
          - {type: array, items: {type: number}, minItems: 1}
      initial_velocities_mps:
        oneOf:
          - {type: number}
          - {type: array, items: {type: number}, minItems: 2}
      timing_repeats:
        description: this scenario's control.timing_repeats (a long scenario times fewer runs)
        type: integer
        minimum: 1
      human:
        description: the closed loop's HV, a SUMO human (docs/sumo.md); none - ARX + exact GP
        enum: [sumo_idm, sumo_krauss]
    allOf:
      - oneOf:
          - {required: [initial_positions_m]}
          - {required: [initial_gaps_m]}
      - oneOf:
          - {required: [reference_mps]}
          - {required: [reference_profile]}
    additionalProperties: false
  published:
    type: object
    required: [enabled, scenario, parting_mps, calibration]
    properties:
      enabled: {type: boolean}
      scenario: {type: string}
      parting_mps: {type: number, exclusiveMinimum: 0}
      calibration:
        type: object
        required: [starts, ml2_starts]
        properties:
          starts: {$ref: "#/$defs/calibration_starts"}
          ml2_starts: {$ref: "#/$defs/calibration_starts"}
        additionalProperties: false
    additionalProperties: false
  calibration_starts:
    type: array
    minItems: 1
    items:
      type: array
      items: {type: number, exclusiveMinimum: 0}
      minItems: 2
      maxItems: 2
