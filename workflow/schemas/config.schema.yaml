$schema: "https://json-schema.org/draft/2020-12/schema"
description: Configuration of the towing-kite reproduction (documented key by key in config/README.md).
type: object
required: [seed, kite, sim, ekf, nmpc, draws, campaigns]
additionalProperties: false
definitions:
  interval:
    type: array
    items: {type: number}
    minItems: 2
    maxItems: 2
  positive: {type: number, exclusiveMinimum: 0}
properties:
  seed: {type: integer, minimum: 0}
  kite:
    type: object
    additionalProperties: false
    required: [area, tether_length, c_tilde, beta, rho, h_min, u_max]
    properties:
      area: {$ref: "#/definitions/positive"}
      tether_length: {$ref: "#/definitions/positive"}
      c_tilde: {type: number, minimum: 0, maximum: 0.2}
      beta: {type: number, minimum: -1.5707963267948966, maximum: 1.5707963267948966}
      rho: {$ref: "#/definitions/positive"}
      h_min: {type: number, minimum: 0}
      u_max: {$ref: "#/definitions/positive"}
  sim:
    type: object
    additionalProperties: false
    required: [t_e, plant_substeps]
    properties:
      t_e: {type: number, exclusiveMinimum: 0, maximum: 1}
      plant_substeps: {type: integer, minimum: 1, maximum: 1000}
  ekf:
    type: object
    additionalProperties: false
    required: [Q, R, P0, E0_init, v0_init]
    properties:
      Q: {type: array, items: {$ref: "#/definitions/positive"}, minItems: 5, maxItems: 5}
      R: {type: array, items: {$ref: "#/definitions/positive"}, minItems: 2, maxItems: 2}
      P0: {type: array, items: {$ref: "#/definitions/positive"}, minItems: 5, maxItems: 5}
      E0_init: {$ref: "#/definitions/positive"}
      v0_init: {$ref: "#/definitions/positive"}
  nmpc:
    type: object
    additionalProperties: false
    required: [horizon, t_c, rk4_substeps, E0_scenarios, v0_scenarios, w_F, w_u, w_s, solver, max_iter, tol]
    properties:
      horizon: {type: integer, minimum: 1, maximum: 400}
      t_c: {type: number, exclusiveMinimum: 0}
      rk4_substeps: {type: integer, minimum: 1, maximum: 20}
      E0_scenarios: {type: array, items: {$ref: "#/definitions/positive"}, minItems: 2, maxItems: 2}
      v0_scenarios: {type: array, items: {$ref: "#/definitions/positive"}, minItems: 2, maxItems: 2}
      w_F: {type: number, minimum: 0}
      w_u: {type: number, minimum: 0}
      w_s: {type: number, minimum: 0}
      solver: {enum: [tree_ip, fatrop, ipopt]}
      max_iter: {type: integer, minimum: 1, maximum: 10000}
      tol: {type: number, exclusiveMinimum: 0, maximum: 0.1}
      fatrop_tol: {oneOf: [{type: "null"}, {type: number, exclusiveMinimum: 0, maximum: 0.1}]}
      mu_init: {type: number, exclusiveMinimum: 0, exclusiveMaximum: 1}
      compiled: {type: boolean}
      bound_push: {type: number, exclusiveMinimum: 0, exclusiveMaximum: 1}
      layout: {enum: [stacked, series]}
      fatrop_extra: {type: object, additionalProperties: {type: [number, boolean]}}
  draws:
    type: object
    additionalProperties: false
    required: [E0, v_m, v_A, v_f, v_off, theta0, phi0, psi0]
    properties:
      E0: {$ref: "#/definitions/interval"}
      v_m: {$ref: "#/definitions/interval"}
      v_A: {$ref: "#/definitions/interval"}
      v_f: {$ref: "#/definitions/interval"}
      v_off: {$ref: "#/definitions/interval"}
      theta0: {$ref: "#/definitions/interval"}
      phi0: {$ref: "#/definitions/interval"}
      psi0: {$ref: "#/definitions/interval"}
  campaigns:
    type: object
    minProperties: 1
    propertyNames: {pattern: "^[A-Za-z0-9_-]+$"}
    additionalProperties:
      type: object
      additionalProperties: false
      required: [controller, eta, t_c, noise_std, runs, duration, draw_set, shards]
      properties:
        controller: {enum: [rnmpc, nn, nnq]}
        model: {type: string}
        role: {enum: [train, test, sweep, guarantee]}
        source: {enum: [host, hil]}
        eta:
          oneOf:
            - {type: number, minimum: 0, maximum: 100}
            - {const: backoff}
            - type: object
              additionalProperties: false
              required: [uniform]
              properties: {uniform: {$ref: "#/definitions/interval"}}
        t_c: {type: number, exclusiveMinimum: 0, maximum: 10}
        noise_std: {type: number, minimum: 0, maximum: 1}
        runs: {type: integer, minimum: 1, maximum: 100000}
        duration: {type: number, exclusiveMinimum: 0, maximum: 3600}
        draw_set: {type: string, minLength: 1}
        shards: {type: integer, minimum: 1, maximum: 10000}
  train:
    type: object
    additionalProperties: false
    properties:
      layers: {type: integer, minimum: 1, maximum: 64}
      width: {type: integer, minimum: 1, maximum: 1024}
      features: {enum: [x3, x3u]}
      lr: {$ref: "#/definitions/positive"}
      batch_size: {type: integer, minimum: 1}
      max_epochs: {type: integer, minimum: 1}
      patience: {type: integer, minimum: 1}
      val_fraction: {type: number, exclusiveMinimum: 0, exclusiveMaximum: 1}
      seed: {type: integer, minimum: 0}
  models:
    type: object
    propertyNames: {pattern: "^[A-Za-z0-9_-]+$"}
    additionalProperties:
      type: object
      required: [campaign]
      properties:
        campaign: {type: string}
  verification:
    type: object
    properties:
      sweep_campaign: {type: string, minLength: 1}
      window_s: {$ref: "#/definitions/positive"}
      eta_grid_m: {$ref: "#/definitions/positive"}
      eta_override: {oneOf: [{type: "null"}, {type: number, minimum: 0}]}
      confidence: {type: number, exclusiveMinimum: 0, exclusiveMaximum: 1}
  firmware:
    type: object
    properties:
      reply_poll_s: {type: number, minimum: 0}
  report:
    type: object
