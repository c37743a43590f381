$schema: "https://json-schema.org/draft/2020-12/schema"
description: configuration of the mixed-platoon pipeline (workflow/config.yaml)
type: object
required: [raw_url, raw_sha256, dataset, run_variants, defaults, variants]
properties:
  raw_mat:
    type: [string, "null"]
    description: path to G1.mat; null downloads raw_url
  raw_url: {type: string}
  raw_sha256: {type: string, pattern: "^[0-9a-f]{64}$"}
  dataset:
    type: object
    required: [name, source, train, test]
    properties:
      name: {type: string, pattern: "^[A-Za-z0-9_.-]+$"}
      source: {enum: [g1_mat, csv]}
      train: {type: array, minItems: 1, items: {type: string, pattern: "^[^_]+_.+$"}}
      test: {type: array, minItems: 1, items: {type: string, pattern: "^[^_]+_.+$"}}
    additionalProperties: false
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
      evaluate: {$ref: "#/$defs/evaluate"}
      control: {$ref: "#/$defs/control"}
  variants:
    type: object
    additionalProperties:
      type: object
      properties:
        identify: {type: object}
        gp: {type: object}
        evaluate: {type: object}
        control: {type: object}
      additionalProperties: false
  scenarios:
    type: object
    minProperties: 1
    propertyNames: {pattern: "^[A-Za-z0-9_]+$"}
    additionalProperties: {$ref: "#/$defs/scenario"}
$defs:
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
    required: [model_dt_s, tf_source, profiles_from, reference_tf, fit]
    properties:
      model_dt_s: {type: number, exclusiveMinimum: 0}
      tf_source: {enum: [fitted, reference]}
      profiles_from: {enum: [all, train]}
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
  gp_relative_pair:
    type: array
    items: {type: number, exclusiveMinimum: 0}
    minItems: 2
    maxItems: 2
  gp:
    type: object
    required: [stride, min_points, seed, threads, check_points, exact, sparse]
    properties:
      stride: {type: integer, minimum: 1}
      min_points: {type: integer, minimum: 2}
      seed: {type: integer, minimum: 0}
      threads: {type: integer, minimum: 1}
      check_points: {type: integer, minimum: 1}
      exact:
        type: object
        required: [starts, bounds, screen_stride, max_iterations]
        properties:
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
  evaluate:
    type: object
    required: [timing, band_sigma, comparison_log]
    properties:
      timing:
        type: object
        required: [points, calls, warmup_calls, max_seconds, rounds, seed]
        properties:
          points: {type: array, minItems: 1, items: {type: integer, minimum: 1}}
          calls: {type: integer, minimum: 1}
          warmup_calls: {type: integer, minimum: 0}
          max_seconds: {type: number, exclusiveMinimum: 0}
          rounds: {type: integer, minimum: 1}
          seed: {type: integer, minimum: 0}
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
               sensitivity]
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
      reference_preview: {type: boolean}
      plant_v_hv_min_mps: {type: [number, "null"]}
      arx_round_decimals: {type: [integer, "null"], minimum: 0}
      feasibility_tol: {type: number, exclusiveMinimum: 0}
      warm_start: {type: boolean}
      jit_plan_function: {type: boolean}
      timing_repeats: {type: integer, minimum: 1}
      formulation: {enum: [condensed]}
      solver: {enum: [qpoases, osqp, hpipm, daqp, proxqp, highs, qrqp, ipopt]}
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
                solver: {enum: [qpoases, osqp, hpipm, daqp, proxqp, highs, qrqp, ipopt]}
                rebuild: {type: boolean}
              additionalProperties: false
        additionalProperties: false
      sensitivity:
        type: object
        required: [scenario, cases]
        properties:
          scenario: {type: string}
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
  scenario:
    type: object
    required: [n_av, duration_s, reference_mps]
    properties:
      n_av: {type: integer, minimum: 1}
      duration_s: {type: number, exclusiveMinimum: 0}
      reference_mps:
        type: array
        minItems: 1
        items: {type: array, items: {type: number}, minItems: 2, maxItems: 2}
      initial_positions_m: {type: array, items: {type: number}, minItems: 2}
      initial_gaps_m:
        oneOf:
          - {type: number}
          - {type: array, items: {type: number}, minItems: 1}
      initial_velocities_mps:
        oneOf:
          - {type: number}
          - {type: array, items: {type: number}, minItems: 2}
    oneOf:
      - {required: [initial_positions_m]}
      - {required: [initial_gaps_m]}
    additionalProperties: false
