$schema: "https://json-schema.org/draft/2020-12/schema"
description: >-
  Configuration of the towing-kite reproduction, documented key by key in config/README.md#keys. Closed: every
  section lists its keys, every key is required (there are no hidden defaults), an unknown key is an error.
  towkite.configuration checks it with a strict type checker: an "integer" is an integer (2.0 is not), a
  "number" is finite (NaN and inf are not numbers), and a "pattern" matches the whole string (re.fullmatch, so
  "name\n" is no name). Every integer has a maximum. A bound's "$comment" gives its reason (the
  messages quote it) and names the code's constant where the code enforces the same bound
  (tests/test_config_bounds.py checks that they agree).
type: object
required: [seed, kite, sim, ekf, nmpc, nmpc_solver, draws, campaigns, failure_budget, train, models, verification, firmware,
           report]
additionalProperties: false
$defs:
  interval:
    type: array
    items: {type: number}
    minItems: 2
    maxItems: 2
  positive: {type: number, exclusiveMinimum: 0}
  name: {type: string, pattern: "^[A-Za-z0-9_-]+$"}
  probability: {type: number, exclusiveMinimum: 0, exclusiveMaximum: 1}
  open_unit: {type: number, exclusiveMinimum: 0, exclusiveMaximum: 1}
  solver_tol:
    type: number
    exclusiveMinimum: 0
    maximum: 0.1
    $comment: "towkite.nmpc.settings.TOL_MAX: a looser tolerance is no convergence test"
  solver_max_iter:
    type: integer
    minimum: 1
    maximum: 10000
    $comment: "tree_ip sizes its line-search filter from it (one workspace block)"
  train_keys:
    type: object
    properties:
      layers: {type: integer, minimum: 1, maximum: 64}
      width: {type: integer, minimum: 1, maximum: 1024}
      features: {enum: [x3, x3u]}
      lr: {type: number, exclusiveMinimum: 0, maximum: 1}
      batch_size:
        type: integer
        minimum: 1
        maximum: 2147483647
        $comment: &count "a 32-bit count, far beyond any training the pipeline runs"
      max_epochs: {type: integer, minimum: 1, maximum: 2147483647, $comment: *count}
      patience: {type: integer, minimum: 1, maximum: 2147483647, $comment: *count}
      val_fraction: {type: number, exclusiveMinimum: 0, exclusiveMaximum: 1}
      seed:
        type: integer
        minimum: 0
        maximum: 9223372036854775807
        $comment: &seed "towkite.sim.draws.SEED_MAX = 2**63 - 1: an int64, which numpy, torch and the tables take"
properties:
  seed: {type: integer, minimum: 0, maximum: 9223372036854775807, $comment: *seed}
  kite:
    type: object
    additionalProperties: false
    required: [area, tether_length, c_tilde, beta, rho, h_min, u_max]
    properties:
      area: {$ref: "#/$defs/positive"}
      tether_length: {$ref: "#/$defs/positive"}
      c_tilde: {type: number, minimum: 0, maximum: 0.2}
      beta: {type: number, minimum: -1.5707963267948966, maximum: 1.5707963267948966}
      rho: {$ref: "#/$defs/positive"}
      h_min: {type: number, minimum: 0}
      u_max: {$ref: "#/$defs/positive"}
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
      Q: {type: array, items: {$ref: "#/$defs/positive"}, minItems: 5, maxItems: 5}
      R: {type: array, items: {$ref: "#/$defs/positive"}, minItems: 2, maxItems: 2}
      P0: {type: array, items: {$ref: "#/$defs/positive"}, minItems: 5, maxItems: 5}
      E0_init: {$ref: "#/$defs/positive"}
      v0_init: {$ref: "#/$defs/positive"}
  nmpc:
    type: object
    additionalProperties: false
    required: [horizon, t_c, rk4_substeps, E0_scenarios, v0_scenarios, w_F, w_u, w_s]
    properties:
      horizon: {type: integer, minimum: 1, maximum: 400}
      t_c: {type: number, exclusiveMinimum: 0, maximum: 10}
      rk4_substeps: {type: integer, minimum: 1, maximum: 20}
      E0_scenarios: {type: array, items: {$ref: "#/$defs/positive"}, minItems: 2, maxItems: 2}
      v0_scenarios: {type: array, items: {$ref: "#/$defs/positive"}, minItems: 2, maxItems: 2}
      w_F: {type: number, minimum: 0}
      w_u: {type: number, minimum: 0}
      w_s: {type: number, minimum: 0}
  nmpc_solver:
    type: object
    additionalProperties: false
    required: [name, tree_ip, fatrop, ipopt]
    properties:
      name: {enum: [tree_ip, fatrop, ipopt]}
      tree_ip:
        type: object
        additionalProperties: false
        required: [tol, max_iter, mu_init, bound_push, warm_start]
        properties:
          tol: {$ref: "#/$defs/solver_tol"}
          max_iter: {$ref: "#/$defs/solver_max_iter"}
          mu_init: {$ref: "#/$defs/open_unit"}
          bound_push: {$ref: "#/$defs/open_unit"}
          warm_start: {enum: [primal, primal_dual]}
      fatrop:
        type: object
        additionalProperties: false
        required: [tol, max_iter, mu_init, bound_push, compiled, layout]
        properties:
          tol: {$ref: "#/$defs/solver_tol"}
          max_iter: {$ref: "#/$defs/solver_max_iter"}
          mu_init: {$ref: "#/$defs/open_unit"}
          bound_push: {$ref: "#/$defs/open_unit"}
          compiled: {type: boolean}
          layout: {enum: [stacked, series]}
          # optional: further fatrop options passed verbatim; absent = none
          extra: {type: object, additionalProperties: {type: [number, boolean]}}
      ipopt:
        type: object
        additionalProperties: false
        required: [tol, max_iter]
        properties:
          tol: {$ref: "#/$defs/solver_tol"}
          max_iter: {$ref: "#/$defs/solver_max_iter"}
  draws:
    type: object
    additionalProperties: false
    required: [E0, v_m, v_A, v_f, v_off, theta0, phi0, psi0]
    properties:
      E0: {$ref: "#/$defs/interval"}
      v_m: {$ref: "#/$defs/interval"}
      v_A: {$ref: "#/$defs/interval"}
      v_f: {$ref: "#/$defs/interval"}
      v_off: {$ref: "#/$defs/interval"}
      theta0: {$ref: "#/$defs/interval"}
      phi0: {$ref: "#/$defs/interval"}
      psi0: {$ref: "#/$defs/interval"}
  campaigns:
    type: object
    minProperties: 1
    propertyNames: {pattern: "^[A-Za-z0-9_-]+$"}
    additionalProperties:
      type: object
      additionalProperties: false
      required: [controller, eta, t_c, noise_std, runs, duration, draw_set, shards, role, source]
      properties:
        controller: {enum: [rnmpc, nn, nnq]}
        model: {$ref: "#/$defs/name"}
        role: {enum: [train, test, sweep, guarantee, validation, certificate, pairing]}
        source: {enum: [host, hil, native]}
        # a training campaign's own initial-state box, inside draws (checked at DAG build)
        box:
          type: object
          additionalProperties: false
          minProperties: 1
          properties: {theta0: {$ref: "#/$defs/interval"}, phi0: {$ref: "#/$defs/interval"},
                       psi0: {$ref: "#/$defs/interval"}}
        # the network flies and the robust NMPC labels every estimate it visits (data aggregation)
        label: {enum: [rnmpc]}
        # fly the `runs` runs of that campaign with the largest dips (its draws, its conditions)
        select: {$ref: "#/$defs/name"}
        eta:
          oneOf:
            - {type: number, minimum: 0, maximum: 100}
            - {const: backoff}
            - type: object
              additionalProperties: false
              required: [uniform]
              properties: {uniform: {$ref: "#/$defs/interval"}}
        t_c: {type: number, exclusiveMinimum: 0, maximum: 10}
        noise_std: {type: number, minimum: 0, maximum: 1}
        runs: {type: integer, minimum: 1, maximum: 100000}
        duration: {type: number, exclusiveMinimum: 0, maximum: 3600}
        draw_set: {$ref: "#/$defs/name"}
        shards: {type: integer, minimum: 1, maximum: 10000}
      # a network campaign names its network; an NMPC campaign has none
      if: {properties: {controller: {enum: [nn, nnq]}}}
      then: {required: [model]}
      else: {not: {required: [model]}}
  failure_budget:
    type: object
    additionalProperties: false
    required: [max_rate, max_count, lost_run_window_s]
    properties:
      max_rate: {type: number, minimum: 0, maximum: 1}
      max_count: {type: integer, minimum: 0, maximum: 9223372036854775807, $comment: "a signed 64-bit count"}
      lost_run_window_s: {type: number, minimum: 0}
  train:
    $ref: "#/$defs/train_keys"
    required: [layers, width, features, lr, batch_size, max_epochs, patience, val_fraction, seed]
    unevaluatedProperties: false
  models:
    type: object
    propertyNames: {pattern: "^[A-Za-z0-9_-]+$"}
    additionalProperties:
      # the training campaign, and any `train` key to override for this network
      $ref: "#/$defs/train_keys"
      required: [campaign]
      properties:
        campaign:
          oneOf:
            - {$ref: "#/$defs/name"}
            - {type: array, items: {$ref: "#/$defs/name"}, minItems: 1, uniqueItems: true}
        # start from this trained network (a key of models): its weights and scalings
        init: {$ref: "#/$defs/name"}
      unevaluatedProperties: false
  verification:
    type: object
    additionalProperties: false
    required: [rule, sweep_campaign, window_s, eta_grid_m, eta_override, curve, random_state, certified,
               guarantee_campaigns, certificates, joint_certificates, ledger, family, figure_eight, confidence,
               runs_needed]
    properties:
      rule: {enum: [certified, paper]}
      certified:
        type: object
        additionalProperties: false
        required: [dip_campaigns, margin_m, tail_quantile]
        properties:
          dip_campaigns: {type: array, items: {$ref: "#/$defs/name"}, minItems: 1, uniqueItems: true}
          margin_m: {type: number, minimum: 0, maximum: 50}
          tail_quantile: {$ref: "#/$defs/probability"}
      certificates:
        type: object
        minProperties: 1
        propertyNames: {pattern: "^[A-Za-z0-9_-]+$"}
        additionalProperties:
          type: object
          additionalProperties: false
          required: [campaign, target]
          properties:
            campaign: {$ref: "#/$defs/name"}
            target: {$ref: "#/$defs/probability"}
            # the event each run is a trial of (towkite.verify.ledger.CLAIMS): absent = h >= h_min throughout
            claim: {type: string, pattern: "^(floor|thrust):[0-9]+([.][0-9]+)?$"}
            # a thrust claim's RNMPC campaign (role pairing) on the certificate's first draws
            reference: {$ref: "#/$defs/name"}
      joint_certificates: {type: array, items: {$ref: "#/$defs/name"}, minItems: 1, uniqueItems: true}
      # the certificate ledger (a CSV file the pipeline reads, never writes), relative to the working directory
      ledger: {type: string, pattern: "^[A-Za-z0-9_./-]+[.]csv$"}
      family:
        type: object
        additionalProperties: false
        required: [name, delta, budget]
        properties:
          name: {$ref: "#/$defs/name"}
          delta: {type: number, exclusiveMinimum: 0, maximum: 0.5}
          budget: {type: integer, minimum: 1, maximum: 1000}
      # a lost figure-eight, from ψ (towkite.verify.figure_eight)
      figure_eight:
        type: object
        additionalProperties: false
        required: [window_s, min_span_rad, max_winding_rad]
        properties:
          window_s: {type: number, exclusiveMinimum: 0, maximum: 3600}
          min_span_rad: {type: number, minimum: 0, maximum: 1000}
          max_winding_rad: {type: number, minimum: 0, maximum: 1000}
      sweep_campaign: {$ref: "#/$defs/name"}
      window_s: {$ref: "#/$defs/positive"}
      eta_grid_m: {$ref: "#/$defs/positive"}
      eta_override: {oneOf: [{type: "null"}, {type: number, minimum: 0, maximum: 100}]}
      curve:
        type: object
        additionalProperties: false
        required: [eta_min, eta_max, step]
        properties:
          eta_min: {type: number, minimum: 0}
          eta_max: {type: number, minimum: 0}
          step: {$ref: "#/$defs/positive"}
      random_state:
        type: integer
        minimum: 0
        maximum: 4294967295
        $comment: "towkite.verify.psat.RANDOM_STATE_MAX: scikit-learn's seeds are 32-bit"
      guarantee_campaigns: {type: array, items: {$ref: "#/$defs/name"}, minItems: 1, uniqueItems: true}
      confidence: {$ref: "#/$defs/probability"}
      runs_needed:
        type: array
        items:
          type: object
          additionalProperties: false
          required: [epsilon, delta]
          properties:
            epsilon: {$ref: "#/$defs/probability"}
            delta: {$ref: "#/$defs/probability"}
  firmware:
    type: object
    additionalProperties: false
    required: [models, primary_model, icount_shift, stack_reserve, timeout_s, reply_poll_s, campaign_link,
               check_steps, timing_steps, cpi_assumed, clock_mhz, agreement, equality]
    properties:
      models: {type: array, items: {$ref: "#/$defs/name"}, minItems: 1, uniqueItems: true}
      primary_model: {$ref: "#/$defs/name"}
      icount_shift:
        type: integer
        minimum: 0
        maximum: 10
        $comment: "towkite.embedded.qemu.ICOUNT_SHIFT_MAX: QEMU's -icount shift"
      stack_reserve:
        type: integer
        minimum: 1024
        maximum: 65536
        $comment: "towkite.embedded.firmware.STACK_RESERVE_MIN: firmware/linker.ld asserts __stack_size >= 1024 [B]"
      timeout_s: {type: number, exclusiveMinimum: 0, maximum: 600}
      reply_poll_s: {type: number, minimum: 0, maximum: 1}
      campaign_link: {enum: [uart, semihost]}
      check_steps:
        type: integer
        minimum: 1
        maximum: 1000000
        $comment: &steps "each step is an emulator round trip whose reply is kept"
      timing_steps: {type: integer, minimum: 1, maximum: 1000000, $comment: *steps}
      cpi_assumed: {type: number, exclusiveMinimum: 0, maximum: 10}
      clock_mhz: {type: number, exclusiveMinimum: 0, maximum: 10000}
      equality:
        type: object
        additionalProperties: false
        required: [runs, uart_runs]
        properties:
          # the first runs of every native campaign flown again under QEMU (capped at the campaign's runs); of them
          # uart_runs on the UART image too (uart_runs <= runs, checked at DAG build)
          runs: {type: integer, minimum: 1, maximum: 100000, $comment: &proof "runs of 70 s cost about 1 s each"}
          uart_runs: {type: integer, minimum: 0, maximum: 100000, $comment: *proof}
      agreement:
        type: object
        additionalProperties: false
        required: [campaign, runs]
        properties:
          campaign: {$ref: "#/$defs/name"}
          # run indices of the agreement campaign: below its runs (checked at DAG build)
          runs:
            type: array
            items:
              type: integer
              minimum: 0
              maximum: 99999
              $comment: "a run index; campaigns have at most 100000 runs"
            minItems: 1
            uniqueItems: true
  report:
    type: object
    additionalProperties: false
    required: [figure_campaigns, figure_run, feature_comparison, noise, speed_campaign, require,
               readme_skip_sections, title]
    properties:
      figure_campaigns:
        type: object
        additionalProperties: false
        required: [rnmpc, nn]
        properties: {rnmpc: {$ref: "#/$defs/name"}, nn: {$ref: "#/$defs/name"}}
      # below the figure campaigns' runs (checked at DAG build)
      figure_run:
        type: integer
        minimum: 0
        maximum: 99999
        $comment: "a run index; campaigns have at most 100000 runs"
      feature_comparison:   # null: no input study in this run
        oneOf:
          - {type: "null"}
          - type: object
            additionalProperties: false
            required: [x3, x3u]
            properties: {x3: {$ref: "#/$defs/name"}, x3u: {$ref: "#/$defs/name"}}
      noise:
        type: object
        additionalProperties: false
        required: [base, low, high]
        properties: {base: {$ref: "#/$defs/name"}, low: {$ref: "#/$defs/name"}, high: {$ref: "#/$defs/name"}}
      speed_campaign: {$ref: "#/$defs/name"}
      require: {type: array, items: {enum: [nmpc_bench, nn_bench, nmpc_quality, hil_agreement]}, uniqueItems: true}
      readme_skip_sections: {type: array, items: {type: string}}
      title: {type: string, minLength: 1}
