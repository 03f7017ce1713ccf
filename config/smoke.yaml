# The same DAG as config.yaml at tiny sizes: seconds per job. Used by the tests and CI.
seed: 7

kite: {area: 300.0, tether_length: 400.0, c_tilde: 0.028, beta: 0.0, rho: 1.0, h_min: 100.0, u_max: 10.0}
sim: {t_e: 0.05, plant_substeps: 10}
ekf:
  Q: [0.001, 0.001, 0.05, 0.005, 1.0]
  R: [0.01, 0.01]
  P0: [0.01, 0.01, 0.01, 0.1, 0.2]
  E0_init: 5.0
  v0_init: 10.0
nmpc:
  horizon: 20
  t_c: 0.15
  rk4_substeps: 1
  E0_scenarios: [4.0, 6.0]
  v0_scenarios: [7.0, 13.0]
  w_F: 1.0e-4
  w_u: 0.5
  w_s: 1000.0
nmpc_solver:
  name: tree_ip
  tree_ip: {tol: 1.0e-4, max_iter: 200, mu_init: 0.1, bound_push: 5.0e-2, warm_start: primal_dual}
  fatrop: {tol: 1.0e-4, max_iter: 200, mu_init: 0.1, bound_push: 5.0e-2, compiled: true, layout: series}
  ipopt: {tol: 1.0e-6, max_iter: 200}
draws:
  E0: [4.0, 6.0]
  v_m: [8.0, 12.0]
  v_A: [0.0, 1.0]
  v_f: [0.05, 0.15]
  v_off: [0.0, 6.283185307179586]
  theta0: [0.5, 0.7]
  phi0: [-0.3, 0.3]
  psi0: [-1.0, 1.0]
campaigns:
  train_eta0:                 {controller: rnmpc, eta: 0.0, t_c: 0.15, noise_std: 0.01, runs: 3, duration: 3.0, draw_set: train_eta0, shards: 2, role: train, source: host}
  test_rnmpc_eta0:            {controller: rnmpc, eta: 0.0, t_c: 0.15, noise_std: 0.01, runs: 2, duration: 3.0, draw_set: test, shards: 2, role: test, source: host}
  nn_eta0_tc150:              {controller: nn, model: nn_eta0, eta: 0.0, t_c: 0.15, noise_std: 0.01, runs: 2, duration: 3.0, draw_set: test, shards: 1, role: test, source: host}
  nn_eta0_tc100:              {controller: nn, model: nn_eta0, eta: 0.0, t_c: 0.1, noise_std: 0.01, runs: 2, duration: 3.0, draw_set: test, shards: 1, role: test, source: host}
  nn_eta0_tc50:               {controller: nn, model: nn_eta0, eta: 0.0, t_c: 0.05, noise_std: 0.01, runs: 2, duration: 3.0, draw_set: test, shards: 1, role: test, source: host}
  nn_eta0_x3u_tc150:          {controller: nn, model: nn_eta0_x3u, eta: 0.0, t_c: 0.15, noise_std: 0.01, runs: 2, duration: 3.0, draw_set: test, shards: 1, role: test, source: host}
  eta_sweep:                  {controller: rnmpc, eta: {uniform: [0.0, 10.0]}, t_c: 0.15, noise_std: 0.01, runs: 4, duration: 2.0, draw_set: eta_sweep, shards: 2, role: sweep, source: host}
  test_rnmpc_eta:             {controller: rnmpc, eta: backoff, t_c: 0.15, noise_std: 0.01, runs: 2, duration: 3.0, draw_set: test, shards: 2, role: test, source: host}
  train_eta:                  {controller: rnmpc, eta: backoff, t_c: 0.15, noise_std: 0.01, runs: 3, duration: 3.0, draw_set: train_eta, shards: 2, role: train, source: host}
  dagger_1:                   {controller: nn, model: nn_eta, label: rnmpc, eta: backoff, t_c: 0.15, noise_std: 0.01, runs: 2, duration: 3.0, draw_set: dagger_1, shards: 1, role: train, source: host}
  dagger_2:                   {controller: nn, model: nn_eta_d1, label: rnmpc, select: val_nn_eta_d1, eta: backoff, t_c: 0.15, noise_std: 0.01, runs: 2, duration: 3.0, draw_set: validation, shards: 1, role: train, source: host}
  val_nn_eta:                 {controller: nn, model: nn_eta, eta: backoff, t_c: 0.15, noise_std: 0.01, runs: 3, duration: 3.0, draw_set: validation, shards: 1, role: validation, source: host}
  val_nn_eta_d1:              {controller: nn, model: nn_eta_d1, eta: backoff, t_c: 0.15, noise_std: 0.01, runs: 3, duration: 3.0, draw_set: validation, shards: 1, role: validation, source: host}
  val_nn_eta_d2:              {controller: nn, model: nn_eta_d2, eta: backoff, t_c: 0.15, noise_std: 0.01, runs: 3, duration: 3.0, draw_set: validation_2, shards: 1, role: validation, source: host}
  val_native_nn_eta_d2:       {controller: nn, source: native, model: nn_eta_d2, eta: backoff, t_c: 0.15, noise_std: 0.01, runs: 3, duration: 3.0, draw_set: validation_3, shards: 1, role: validation}
  val_native_nnq_eta_d2:      {controller: nnq, source: native, model: nn_eta_d2, eta: backoff, t_c: 0.15, noise_std: 0.01, runs: 3, duration: 3.0, draw_set: validation_3, shards: 1, role: validation}
  nn_eta_tc150:               {controller: nn, model: nn_eta_d2, eta: backoff, t_c: 0.15, noise_std: 0.01, runs: 2, duration: 3.0, draw_set: test, shards: 1, role: test, source: host}
  nn_eta_tc100:               {controller: nn, model: nn_eta_d2, eta: backoff, t_c: 0.1, noise_std: 0.01, runs: 2, duration: 3.0, draw_set: test, shards: 1, role: test, source: host}
  nn_eta_tc50:                {controller: nn, model: nn_eta_d2, eta: backoff, t_c: 0.05, noise_std: 0.01, runs: 2, duration: 3.0, draw_set: test, shards: 1, role: test, source: host}
  nn_eta_tc150_noise001:      {controller: nn, model: nn_eta_d2, eta: backoff, t_c: 0.15, noise_std: 0.001, runs: 2, duration: 3.0, draw_set: test, shards: 1, role: test, source: host}
  nn_eta_tc150_noise030:      {controller: nn, model: nn_eta_d2, eta: backoff, t_c: 0.15, noise_std: 0.03, runs: 2, duration: 3.0, draw_set: test, shards: 1, role: test, source: host}
  cert_host:                  {controller: nn, model: nn_eta_d2, eta: backoff, t_c: 0.15, noise_std: 0.01, runs: 6, duration: 3.0, draw_set: cert_host_5, shards: 2, role: certificate, source: host}
  cert_hil:                   {controller: nn, source: hil, model: nn_eta_d2, eta: backoff, t_c: 0.15, noise_std: 0.01, runs: 2, duration: 3.0, draw_set: cert_hil_5, shards: 1, role: certificate}
  cert_native:                {controller: nn, source: native, model: nn_eta_d2, eta: backoff, t_c: 0.15, noise_std: 0.01, runs: 4, duration: 3.0, draw_set: cert_native_1, shards: 1, role: certificate}
  pair_rnmpc:                 {controller: rnmpc, eta: backoff, t_c: 0.15, noise_std: 0.01, runs: 2, duration: 3.0, draw_set: cert_native_1, shards: 1, role: pairing, source: host}
  hil_nn_eta0_tc150:          {controller: nn, source: hil, model: nn_eta0, eta: 0.0, t_c: 0.15, noise_std: 0.01, runs: 2, duration: 3.0, draw_set: test, shards: 1, role: test}
  hil_nnq_eta0_tc150:         {controller: nnq, source: hil, model: nn_eta0, eta: 0.0, t_c: 0.15, noise_std: 0.01, runs: 2, duration: 3.0, draw_set: test, shards: 1, role: test}
  hil_nn_eta_tc150:           {controller: nn, source: hil, model: nn_eta_d2, eta: backoff, t_c: 0.15, noise_std: 0.01, runs: 2, duration: 3.0, draw_set: test, shards: 1, role: test}
  hil_nn_eta_tc100:           {controller: nn, source: hil, model: nn_eta_d2, eta: backoff, t_c: 0.1, noise_std: 0.01, runs: 2, duration: 3.0, draw_set: test, shards: 1, role: test}
  hil_nn_eta_tc50:            {controller: nn, source: hil, model: nn_eta_d2, eta: backoff, t_c: 0.05, noise_std: 0.01, runs: 2, duration: 3.0, draw_set: test, shards: 1, role: test}
  hil_nnq_eta_tc150:          {controller: nnq, source: hil, model: nn_eta_d2, eta: backoff, t_c: 0.15, noise_std: 0.01, runs: 2, duration: 3.0, draw_set: test, shards: 1, role: test}

failure_budget:             # a campaign whose failed controller calls exceed both fails its merge, with the counts
  max_rate: 0.01            # fraction of its controller calls
  max_count: 5              # calls (so one fallback in a 40-call smoke campaign passes)
  lost_run_window_s: 10.0   # labels of a lost run (the network took the kite out of the NMPC's box) from this long
                            # before the loss on are counted apart, outside the budget [s] (config/README.md#failure_budget-lost_run_window_s)

verification:
  rule: certified
  certified: {dip_campaigns: [train_eta0, eta_sweep], margin_m: 2.0, tail_quantile: 0.8}
  certificates:             # at these sizes they are expected to fail (6 and 2 runs cannot reach 0.99)
    host: {campaign: cert_host, target: 0.99}
    hil: {campaign: cert_hil, target: 0.99}
    native: {campaign: cert_native, target: 0.99}
    native_floor: {campaign: cert_native, target: 0.99, claim: "floor:1.0"}       # how deep a violation goes
    native_thrust: {campaign: cert_native, target: 0.5, claim: "thrust:0.97", reference: pair_rnmpc}   # vs the RNMPC
  joint_certificates: [host, hil]
  ledger: tests/fixtures/smoke-ledger.csv   # the smoke run's own ledger (a fixture), never the paper's
  family: {name: family-1, delta: 0.0025, budget: 20}
  figure_eight: {window_s: 3.0, min_span_rad: 0.0, max_winding_rad: 7.0}   # 3 s runs: shorter than one figure, so no span is required
  sweep_campaign: eta_sweep
  window_s: 2.0             # must not exceed the smoke sweep's duration
  eta_grid_m: 0.5
  eta_override: null
  curve: {eta_min: 0.0, eta_max: 10.0, step: 0.05}
  random_state: 0
  guarantee_campaigns: [nn_eta_tc150, test_rnmpc_eta]
  confidence: 0.95
  runs_needed:
    - {epsilon: 0.01, delta: 0.05}

train: {layers: 6, width: 10, features: x3, lr: 3.0e-3, batch_size: 32, max_epochs: 300, patience: 40, val_fraction: 0.34, seed: 1}
models:
  nn_eta0:     {campaign: train_eta0, features: x3}
  nn_eta0_x3u: {campaign: train_eta0, features: x3u}
  nn_eta:      {campaign: train_eta, features: x3}
  nn_eta_d1:   {campaign: [train_eta, dagger_1], features: x3, init: nn_eta, patience: 50}
  nn_eta_d2:   {campaign: [train_eta, dagger_1, dagger_2], features: x3, init: nn_eta_d1, patience: 50}

firmware:
  models: [nn_eta0, nn_eta_d2]
  primary_model: nn_eta_d2
  icount_shift: 6
  stack_reserve: 4096
  timeout_s: 5.0
  reply_poll_s: 0.0
  campaign_link: semihost
  check_steps: 10
  timing_steps: 20
  cpi_assumed: 1.25
  clock_mhz: 89.0
  equality: {runs: 2, uart_runs: 1}
  agreement: {campaign: nn_eta_tc150, runs: [0, 1]}

report:                     # the PDF (towkite.report)
  figure_campaigns: {rnmpc: test_rnmpc_eta, nn: nn_eta_tc150}   # Fig. 2/3: same run of both, at the backoff η
  figure_run: 0             # run index drawn in Fig. 2/3
  feature_comparison: {x3: nn_eta0_tc150, x3u: nn_eta0_x3u_tc150}  # the input study, null in the paper config: kept here so that its code stays tested
  noise: {base: nn_eta_tc150, low: nn_eta_tc150_noise001, high: nn_eta_tc150_noise030}
  speed_campaign: test_rnmpc_eta0   # campaign whose solve_s column gives the in-loop NMPC time
  require: []               # optional artifacts that must exist: nmpc_bench, nn_bench, hil_agreement
  readme_skip_sections: [Keys]
  title: "Reproduction: learning-based approximation of robust NMPC with state estimation for a towing kite"
