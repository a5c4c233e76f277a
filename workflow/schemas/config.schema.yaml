$schema: "https://json-schema.org/draft/2020-12/schema"
description: ecmfate workflow configuration (config/config.yaml)
type: object
additionalProperties: false
required: [seeds, tissues, grid]
$defs:
  rate_list:
    type: array
    minItems: 1
    uniqueItems: true
    items: {type: number, exclusiveMinimum: 0}
  prob_list:
    type: array
    minItems: 1
    uniqueItems: true
    items: {type: number, minimum: 0, maximum: 1}
  name:
    type: string
    pattern: "^[A-Za-z][A-Za-z0-9_-]*$"
  point:
    type: object
    additionalProperties: false
    required: [tissue, nu_f, P_f, nu_D, seed]
    properties:
      tissue: {$ref: "#/$defs/name"}
      nu_f: {type: number, exclusiveMinimum: 0}
      P_f: {type: number, minimum: 0, maximum: 1}
      nu_D: {type: number, exclusiveMinimum: 0}
      seed: {type: integer, minimum: 0}
properties:
  seeds:
    type: array
    minItems: 1
    uniqueItems: true
    items: {type: integer, minimum: 0}
  tissues:
    type: object
    minProperties: 1
    propertyNames: {$ref: "#/$defs/name"}
    additionalProperties:
      type: object
      additionalProperties: false
      required: [chi_l, nu_d]
      properties:
        chi_l: {type: number, minimum: 0, exclusiveMaximum: 1}
        nu_d: {type: number, exclusiveMinimum: 0}
  grid:
    type: object
    additionalProperties: false
    required: [tissue, nu_f, P_f, nu_D]
    properties:
      tissue:
        type: array
        minItems: 1
        uniqueItems: true
        items: {$ref: "#/$defs/name"}
      nu_f: {$ref: "#/$defs/rate_list"}
      P_f: {$ref: "#/$defs/prob_list"}
      nu_D: {$ref: "#/$defs/rate_list"}
  model:
    description: overrides of ecmfate.params.Params (checked by name and value against the package)
    type: object
    default: {}
  region:
    enum: [wound, domain]
    default: wound
  calibration:
    description: the calibration study (config/calibration.yaml), checked by workflow/schemas/calibration.schema.yaml
    type: object
  figures:
    type: object
    additionalProperties: false
    properties:
      snapshots:
        type: object
        additionalProperties:
          type: object
          additionalProperties: false
          required: [tissue, nu_D, seed, rows]
          properties:
            tissue: {$ref: "#/$defs/name"}
            nu_D: {type: number, exclusiveMinimum: 0}
            seed: {type: integer, minimum: 0}
            rows:
              type: array
              minItems: 1
              items:
                type: array
                prefixItems: [{type: number, exclusiveMinimum: 0}, {type: number, minimum: 0, maximum: 1}]
                minItems: 2
                maxItems: 2
      times_after_injury:
        type: array
        minItems: 1
        items: {type: number, minimum: 0}
      upsilon:
        type: object
        additionalProperties:
          type: object
          additionalProperties: false
          required: [tissues, nu_D]
          properties:
            tissues:
              type: array
              minItems: 1
              items: {$ref: "#/$defs/name"}
            nu_D: {type: number, exclusiveMinimum: 0}
      model: {$ref: "#/$defs/point"}
      videos:
        type: object
        additionalProperties: {$ref: "#/$defs/point"}
      video_snapshot_every: {type: number, exclusiveMinimum: 0}
      video_fps: {type: integer, minimum: 1}
