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
    required: [identify]
    properties:
      identify: {$ref: "#/$defs/identify"}
  variants:
    type: object
    additionalProperties:
      type: object
      properties:
        identify: {type: object}
      additionalProperties: false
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
