# Paper-scale configuration: `snakemake --cores 2` reproduces the whole paper with it.
# Every key is documented in config/README.md#keys; the schema is workflow/schemas/config.schema.yaml.
seed: 20190318              # root of every random draw (with the draw-set name and the run index)

kite:                       # Table I; area and tether length: docs/design.md
  area: 300.0               # A [m^2]
  tether_length: 400.0      # L_T [m]
  c_tilde: 0.028
  beta: 0.0                 # [rad]
  rho: 1.0                  # [kg/m^3]
  h_min: 100.0              # [m]
  u_max: 10.0

sim:
  t_e: 0.05                 # plant / EKF step [s]
  plant_substeps: 10        # RK4 substeps per t_e of the true plant (error < 1e-8 rad, tested)

ekf:                        # paper §V
  Q: [0.001, 0.001, 0.05, 0.005, 1.0]
  R: [0.01, 0.01]
  P0: [0.01, 0.01, 0.01, 0.1, 0.2]
  E0_init: 5.0
  v0_init: 10.0

nmpc:                       # paper eq. (8), (14), (15)
  horizon: 80
  t_c: 0.15                 # [s]
  rk4_substeps: 1           # RK4 substeps per t_c (one-step error < 2e-7 rad vs an accurate integration, tested)
  E0_scenarios: [4.0, 6.0]
  v0_scenarios: [7.0, 13.0]
  w_F: 1.0e-4               # per N of thrust
  w_u: 0.5
  w_s: 1000.0

nmpc_solver:                # how the nmpc problem is solved: the solver that flies and each solver's own options
  name: tree_ip             # tree_ip (our scenario-tree interior point, fastest), fatrop (general OCP solver) or ipopt (plain baseline)
  tree_ip:
    tol: 1.0e-4             # scaled KKT error; |du0| against a tight IPOPT solve below 1e-4 at half the iterations of 1e-6
    max_iter: 200
    mu_init: 0.1            # IPOPT's; +3.9 % closed-loop thrust over 3e-2 (config/README.md#nmpc_solver-tree_ip)
    bound_push: 5.0e-2
    warm_start: primal_dual # warm multipliers: 23 % fewer iterations (config/README.md#nmpc_solver-tree_ip)
  fatrop:                   # the reference in make bench
    tol: 1.0e-4
    max_iter: 200
    mu_init: 0.1
    bound_push: 5.0e-2
    compiled: true          # exact derivatives from a compiled per-stage library (cached in ~/.cache/towkite)
    layout: series          # four scenarios in series as one OCP of 4(N+1) stages (5 states, 2 inputs)
  ipopt:                    # the plain baseline: IPOPT's defaults but these
    tol: 1.0e-6
    max_iter: 200

draws:                      # the boxes random draws come from
  E0: [4.0, 6.0]
  v_m: [8.0, 12.0]
  v_A: [0.0, 1.0]
  v_f: [0.05, 0.15]
  v_off: [0.0, 6.283185307179586]
  theta0: [0.5, 0.7]
  phi0: [-0.3, 0.3]
  psi0: [-1.0, 1.0]

campaigns:
  train_eta0:                 {controller: rnmpc, eta: 0.0, t_c: 0.15, noise_std: 0.01, runs: 100, duration: 70.0, draw_set: train_eta0, shards: 10, role: train, source: host}
  test_rnmpc_eta0:            {controller: rnmpc, eta: 0.0, t_c: 0.15, noise_std: 0.01, runs: 60, duration: 70.0, draw_set: test, shards: 6, role: test, source: host}
  nn_eta0_tc150:              {controller: nn, model: nn_eta0, eta: 0.0, t_c: 0.15, noise_std: 0.01, runs: 60, duration: 70.0, draw_set: test, shards: 2, role: test, source: host}
  nn_eta0_tc100:              {controller: nn, model: nn_eta0, eta: 0.0, t_c: 0.1, noise_std: 0.01, runs: 60, duration: 70.0, draw_set: test, shards: 2, role: test, source: host}
  nn_eta0_tc50:               {controller: nn, model: nn_eta0, eta: 0.0, t_c: 0.05, noise_std: 0.01, runs: 60, duration: 70.0, draw_set: test, shards: 2, role: test, source: host}
  eta_sweep:                  {controller: rnmpc, eta: {uniform: [0.0, 10.0]}, t_c: 0.15, noise_std: 0.01, runs: 100, duration: 70.0, draw_set: eta_sweep, shards: 10, role: sweep, source: host}
  test_rnmpc_eta:             {controller: rnmpc, eta: backoff, t_c: 0.15, noise_std: 0.01, runs: 60, duration: 70.0, draw_set: test, shards: 6, role: test, source: host}
  train_eta:                  {controller: rnmpc, eta: backoff, t_c: 0.15, noise_std: 0.01, runs: 100, duration: 70.0, draw_set: train_eta, shards: 10, role: train, source: host}
  # data aggregation: the network flies at the backoff, the robust NMPC labels every estimate it visits;
  # step 1 on random draws, step 2 on the 50 runs of 4000 where the step-1 network dipped deepest (select)
  dagger_1:                   {controller: nn, model: nn_eta, label: rnmpc, eta: backoff, t_c: 0.15, noise_std: 0.01, runs: 50, duration: 70.0, draw_set: dagger_1, shards: 4, role: train, source: host}
  dagger_2:                   {controller: nn, model: nn_eta_d1, label: rnmpc, select: val_nn_eta_d1, eta: backoff, t_c: 0.15, noise_std: 0.01, runs: 50, duration: 70.0, draw_set: validation, shards: 4, role: train, source: host}
  # step 3: the deployed network's losses start at two edges of the φ₀ box (ψ₀ pointing inward): the step-2 network
  # flies runs drawn there, labelled (config/README.md#campaigns-name)
  dagger_3a:                  {controller: nn, model: nn_eta_d2, label: rnmpc, eta: backoff, t_c: 0.15, noise_std: 0.01, runs: 60, duration: 70.0, draw_set: dagger_3a, shards: 4, role: train, source: host, box: {phi0: [0.22, 0.30], psi0: [-0.45, -0.2]}}
  dagger_3b:                  {controller: nn, model: nn_eta_d2, label: rnmpc, eta: backoff, t_c: 0.15, noise_std: 0.01, runs: 60, duration: 70.0, draw_set: dagger_3b, shards: 4, role: train, source: host, box: {phi0: [-0.30, -0.22], psi0: [0.1, 0.45]}}
  # each network step on validation draws (the report's progress table); val_nn_eta_d1 is also step 2's pool
  val_nn_eta:                 {controller: nn, model: nn_eta, eta: backoff, t_c: 0.15, noise_std: 0.01, runs: 500, duration: 70.0, draw_set: validation, shards: 2, role: validation, source: host}
  val_nn_eta_d1:              {controller: nn, model: nn_eta_d1, eta: backoff, t_c: 0.15, noise_std: 0.01, runs: 4000, duration: 70.0, draw_set: validation, shards: 8, role: validation, source: host}
  val_nn_eta_d2:              {controller: nn, model: nn_eta_d2, eta: backoff, t_c: 0.15, noise_std: 0.01, runs: 1000, duration: 70.0, draw_set: validation_2, shards: 2, role: validation, source: host}
  # the deployed step-3 network's firmware computation on 20,000 fresh validation runs (the figure-eight target)
  val_native_nn_eta_d3:       {controller: nn, source: native, model: nn_eta_d3, eta: backoff, t_c: 0.15, noise_std: 0.01, runs: 20000, duration: 70.0, draw_set: validation_5, shards: 5, role: validation}
  nn_eta_tc150:               {controller: nn, model: nn_eta_d3, eta: backoff, t_c: 0.15, noise_std: 0.01, runs: 60, duration: 70.0, draw_set: test, shards: 2, role: test, source: host}
  nn_eta_tc100:               {controller: nn, model: nn_eta_d3, eta: backoff, t_c: 0.1, noise_std: 0.01, runs: 60, duration: 70.0, draw_set: test, shards: 2, role: test, source: host}
  nn_eta_tc50:                {controller: nn, model: nn_eta_d3, eta: backoff, t_c: 0.05, noise_std: 0.01, runs: 60, duration: 70.0, draw_set: test, shards: 2, role: test, source: host}
  nn_eta_tc150_noise001:      {controller: nn, model: nn_eta_d3, eta: backoff, t_c: 0.15, noise_std: 0.001, runs: 60, duration: 70.0, draw_set: test, shards: 2, role: test, source: host}
  nn_eta_tc150_noise030:      {controller: nn, model: nn_eta_d3, eta: backoff, t_c: 0.15, noise_std: 0.03, runs: 60, duration: 70.0, draw_set: test, shards: 2, role: test, source: host}
  # the certificates: the deployed network's firmware computation natively (each proved equal to the images under
  # QEMU on its first runs), once, each on draws nothing else has seen; the RNMPC on the first 100 of the 150 ms draws
  cert_native_150:            {controller: nn, source: native, model: nn_eta_d3, eta: backoff, t_c: 0.15, noise_std: 0.01, runs: 20000, duration: 70.0, draw_set: cert_native_150_1, shards: 5, role: certificate}
  cert_native_100:            {controller: nn, source: native, model: nn_eta_d3, eta: backoff, t_c: 0.1, noise_std: 0.01, runs: 5000, duration: 70.0, draw_set: cert_native_100_1, shards: 2, role: certificate}
  cert_native_50:             {controller: nn, source: native, model: nn_eta_d3, eta: backoff, t_c: 0.05, noise_std: 0.01, runs: 5000, duration: 70.0, draw_set: cert_native_50_1, shards: 2, role: certificate}
  cert_native_q15:            {controller: nnq, source: native, model: nn_eta_d3, eta: backoff, t_c: 0.15, noise_std: 0.01, runs: 2000, duration: 70.0, draw_set: cert_native_q15_1, shards: 2, role: certificate}
  pair_rnmpc_150:             {controller: rnmpc, eta: backoff, t_c: 0.15, noise_std: 0.01, runs: 100, duration: 70.0, draw_set: cert_native_150_1, shards: 4, role: pairing, source: host}
  hil_nn_eta0_tc150:          {controller: nn, source: hil, model: nn_eta0, eta: 0.0, t_c: 0.15, noise_std: 0.01, runs: 60, duration: 70.0, draw_set: test, shards: 4, role: test}
  hil_nnq_eta0_tc150:         {controller: nnq, source: hil, model: nn_eta0, eta: 0.0, t_c: 0.15, noise_std: 0.01, runs: 60, duration: 70.0, draw_set: test, shards: 4, role: test}
  hil_nn_eta_tc150:           {controller: nn, source: hil, model: nn_eta_d3, eta: backoff, t_c: 0.15, noise_std: 0.01, runs: 60, duration: 70.0, draw_set: test, shards: 4, role: test}
  hil_nn_eta_tc100:           {controller: nn, source: hil, model: nn_eta_d3, eta: backoff, t_c: 0.1, noise_std: 0.01, runs: 60, duration: 70.0, draw_set: test, shards: 4, role: test}
  hil_nn_eta_tc50:            {controller: nn, source: hil, model: nn_eta_d3, eta: backoff, t_c: 0.05, noise_std: 0.01, runs: 60, duration: 70.0, draw_set: test, shards: 4, role: test}
  hil_nnq_eta_tc150:          {controller: nnq, source: hil, model: nn_eta_d3, eta: backoff, t_c: 0.15, noise_std: 0.01, runs: 60, duration: 70.0, draw_set: test, shards: 4, role: test}

failure_budget:             # a campaign whose failed controller calls exceed both fails its merge, with the counts
  max_rate: 0.01            # fraction of its controller calls
  max_count: 5              # calls (so one fallback in a 40-call smoke campaign passes)
  lost_run_window_s: 10.0   # labels of a lost run (the network took the kite out of the NMPC's box) from this long
                            # before the loss on are counted apart, outside the budget [s] (config/README.md#failure_budget-lost_run_window_s)

verification:               # paper §IV-B/§VI-C; the rules, the window and the rounding: config/README.md#verification
  rule: certified           # the η the backoff campaigns fly: certified (below) or paper (largest violating η of the sweep)
  certified:                # η = next grid step above (largest RNMPC dip + margin_m); towkite.verify.certified
    dip_campaigns: [train_eta0, eta_sweep]   # RNMPC runs whose whole-run dips d = η - min(h - h_min) propose η
    margin_m: 2.5           # the network's allowance on top of the largest RNMPC dip [m] (config/README.md#verification-certified-margin_m)
    tail_quantile: 0.8      # the tail check: exceedances of this pooled dip quantile, low against high η
  certificates:             # ledger statements, each flown once on fresh draws (config/README.md#verification-certificates-name)
    native_150: {campaign: cert_native_150, target: 0.999}
    native_100: {campaign: cert_native_100, target: 0.995}
    native_50: {campaign: cert_native_50, target: 0.995}
    native_q15: {campaign: cert_native_q15, target: 0.99}
    severity_150: {campaign: cert_native_150, target: 0.999, claim: "floor:1.0"}    # P(min h >= h_min - 1 m)
    thrust_150: {campaign: cert_native_150, target: 0.85, claim: "thrust:0.97", reference: pair_rnmpc_150}
  # all hold with confidence >= 1 - Σ δ over their families' statements (Bonferroni)
  joint_certificates: [native_150, native_100, native_50, native_q15, severity_150, thrust_150]
  ledger: verification/ledger.csv   # registered statements, results, spent draw sets (config/README.md#verification-ledger)
  family: {name: family-1, delta: 0.0025, budget: 20}   # new statements: all hold together with >= 1 - 20 x 0.0025 = 95 %
  figure_eight: {window_s: 30.0, min_span_rad: 4.2, max_winding_rad: 7.0}   # lost iff ψ spans less, or winds more, over [0, window_s) [s, rad] (config/README.md#verification-figure_eight)
  sweep_campaign: eta_sweep # campaign whose merged table feeds fit_psat (η per run from U[0, 10])
  window_s: 70.0            # γ_h = +1 iff h >= h_min on t in [0, window_s) [s]; ≤ the sweep's duration;
                            # 70 s = the runs the backoff protects (30 s left violations: config/README.md#verification-window_s)
  eta_grid_m: 0.5           # backoff η = smallest multiple strictly above η_sat [m] (4.7 -> 5.0)
  eta_override: null        # null: use the computed η; a number [m] (e.g. 5.0, the paper's) pins it
  curve: {eta_min: 0.0, eta_max: 10.0, step: 0.05}   # η grid on which p_sat is evaluated [m]
  random_state: 0           # seeds the SVM's Platt-scaling CV and the GP optimizer restarts
  guarantee_campaigns: [nn_eta_tc150, test_rnmpc_eta]   # γ_h over the whole run, Clopper-Pearson (no certificate)
  confidence: 0.95          # 1 - δ of the lower bound on P(γ_h = +1)
  runs_needed:              # (ε, δ) pairs: runs needed, none failing, for P(γ_h=+1) >= 1-ε at 1-δ
    - {epsilon: 0.01, delta: 0.05}
    - {epsilon: 0.005, delta: 0.05}
    - {epsilon: 0.001, delta: 0.05}
    - {epsilon: 0.01, delta: 0.01}

train:                      # paper §III eq. (7), §VI-B: the network approximation (towkite.policy.training)
  layers: 6                 # L hidden layers (int >= 1)
  width: 10                 # M tanh neurons per hidden layer (int >= 1)
  features: x3              # default input (measured, config/README.md#train-features): x3 = [θ̂, φ̂, wrap(ψ̂)] (paper) or x3u = + u_prev
  lr: 1.0e-3                # Adam learning rate (> 0)
  batch_size: 128           # mini-batch size (int >= 1)
  max_epochs: 2000          # upper bound on the epochs (int >= 1)
  patience: 100             # epochs without a new best validation loss before stopping (int >= 1)
  val_fraction: 0.2         # fraction of the runs held out for validation (0 < f < 1), split by run
  seed: 1                   # split, initial weights, batch order (int)

models:                     # results/models/<name>/ ← train on the campaign; other keys override train:
  nn_eta0:     {campaign: train_eta0, features: x3}
  nn_eta:      {campaign: train_eta, features: x3}
  nn_eta_d1:   {campaign: [train_eta, dagger_1], features: x3, init: nn_eta, patience: 50}
  nn_eta_d2:   {campaign: [train_eta, dagger_1, dagger_2], features: x3, init: nn_eta_d1, patience: 50}
  nn_eta_d3:   {campaign: [train_eta, dagger_1, dagger_2, dagger_3a, dagger_3b], features: x3, init: nn_eta_d2, patience: 50}   # the deployed network

firmware:                   # generated C, Cortex-M3 firmware, QEMU HIL
  models: [nn_eta0, nn_eta_d3]  # networks to build firmware for (results/models/<name>/weights.json)
  primary_model: nn_eta_d3  # the deployed (backoff) network, copied to results/firmware/size.json and timing.json
  icount_shift: 6           # QEMU -icount shift: 2^6 ns per instruction (1.6 SysTick ticks each)
  stack_reserve: 4096       # [bytes] stack set aside by the linker (checked against 96 kB RAM)
  timeout_s: 5.0            # host reply timeout per request [s]
  reply_poll_s: 0.0         # HIL campaigns: poll a reply this long before blocking [s]; 0 = block (config/README.md#firmware-reply_poll_s)
  campaign_link: semihost   # HIL campaigns' serial link: semihost (the emulator's pipes, same numbers, ~4x cheaper) or uart
  check_steps: 40           # steps of the post-build run measuring the stack high-water mark
  timing_steps: 200         # steps of the timing run (controller every step: t_c = t_e)
  cpi_assumed: 1.25         # cycles per instruction for the ms figures
  clock_mhz: 89.0           # the paper's Cortex-M3 clock
  equality: {runs: 100, uart_runs: 10}  # native campaigns: their first runs flown again by the semihosting / UART image
  agreement:                # results/hil/agreement.json: host runs replayed open loop on the firmware
    campaign: nn_eta_tc150  # host campaign whose runs are replayed (its model's firmware.elf/firmware_q.elf)
    runs: [0, 1, 2]         # run indices replayed (each a whole run, step for step)

report:                     # the PDF (towkite.report)
  figure_campaigns: {rnmpc: test_rnmpc_eta, nn: nn_eta_tc150}   # Fig. 2/3: same run of both, at the backoff η
  figure_run: 0             # run index drawn in Fig. 2/3
  feature_comparison: null  # the x3 / x3u input study: null (settled, config/README.md#report-feature_comparison) or {x3: <campaign>, x3u: <campaign>}
  noise: {base: nn_eta_tc150, low: nn_eta_tc150_noise001, high: nn_eta_tc150_noise030}
  speed_campaign: test_rnmpc_eta0   # campaign whose solve_s column gives the in-loop NMPC time
  require: []               # optional artifacts that must exist: nmpc_bench, nn_bench, hil_agreement
  readme_skip_sections: [Keys]
  title: "Reproduction: learning-based approximation of robust NMPC with state estimation for a towing kite"
