$schema: "https://json-schema.org/draft/2020-12/schema"
description: >-
  The calibration study (config/calibration.yaml, key `calibration`): named model
  variants (Params overrides) run over named anchor cases with the listed seeds.
type: object
additionalProperties: false
required: [seeds, cases, variants]
$defs:
  name:
    type: string
    pattern: "^[A-Za-z][A-Za-z0-9_]*$"
properties:
  seeds:
    type: array
    minItems: 1
    uniqueItems: true
    items: {type: integer, minimum: 0}
  screen:
    description: true = every variant runs only the first seed, except those listed in `confirm`
    type: boolean
    default: true
  confirm:
    description: variants that run every seed even when screening
    type: array
    uniqueItems: true
    items: {$ref: "#/$defs/name"}
    default: []
  region:
    enum: [wound, domain]
    default: wound
  base:
    description: Params overrides shared by every variant (applied after the main config's `model:`)
    type: object
    default: {}
  cases:
    type: object
    minProperties: 1
    propertyNames: {$ref: "#/$defs/name"}
    additionalProperties:
      type: object
      additionalProperties: false
      required: [tissue, nu_f, P_f, nu_D]
      properties:
        tissue: {type: string, pattern: "^[A-Za-z][A-Za-z0-9_-]*$"}
        nu_f: {type: number, exclusiveMinimum: 0}
        P_f: {type: number, minimum: 0, maximum: 1}
        nu_D: {type: number, exclusiveMinimum: 0}
        figure: {type: string, description: the figure this case comes from (documentation only)}
  variants:
    type: object
    minProperties: 1
    propertyNames: {$ref: "#/$defs/name"}
    additionalProperties:
      type: object
      additionalProperties: false
      properties:
        set:
          description: Params overrides of this variant (names of ecmfate.params.Params)
          type: object
          default: {}
        note: {type: string}
        cases:
          description: run only these cases (default every case)
          type: array
          minItems: 1
          uniqueItems: true
          items: {$ref: "#/$defs/name"}
