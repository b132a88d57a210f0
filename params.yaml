# cutting-dynamics parameters. Validated against pipeline/config.py before any stage runs.
# Units: SI (m, s, N, Pa, J/m^2). Object classes are keyed by name; nothing else lists them.
seed: 0

sim:
  control_hz: 200.0          # 5 ms control period (the paper's sampling)
  substeps: 2                # physics steps per control step
  gui: false
  sensor_noise_n: 0.05       # F/T sensor force noise (std, N)
  knife_length: 0.20
  knife_height: 0.04
  knife_mass: 0.15
  start_clearance: 0.02      # the knife edge starts this far above the object (free space first)
  collect_timeout_s: 60.0
  torque_stop_s: 0.5         # protective stop after this long at a joint torque limit
  torque_limit_scale: 0.085   # the paper's weak YuMi: a push of ~12 N saturates a wrist joint
  torque_limit_ratio: 0.99   # |tau|/limit counted as at the limit
  knife_x: 0.4               # the knife starts above the object's centre at (knife_x, knife_y)
  knife_y: 0.0
  board_thickness: 0.02
  # force law constants shared by all classes (docs/materials.md)
  indent_factor: 1.0         # kappa: wedge contact stiffness = E kappa L_edge (O(1), docs/materials.md)
  blade_stiffness: 1.5e4     # N/m: blade + wrist sensor + arm in series with the contact
  rate_speed: 0.002          # m/s: v0 of the fracture resistance's rate dependence R0 (1 + v/v0)^n
  rate_exponent: 0.3         # n of the rate dependence (0: rate independent)
  xi_max: 1.5                # cap on the slice/push ratio
  push_speed_floor: 1.0e-3   # m/s: slicing slower than this does not count (sensor-noise jiggle is not sawing)
  stick_stiffness: 3000.0    # N/m stick spring of the flank friction
  slice_filter_s: 0.05       # s: xi from the edge velocity low-passed over this time
  board_stiffness: 1.0e4     # N/m
  board_damping: 20.0        # N s/m
  success_margin: 5.0e-4     # m: edge this close to the board = success
  command_lag_s: 0.0425      # s: first-order lag of the arm's velocity loop on u: the YuMi recordings' (velocity_lag fits the sim's training split as their carrot ones, docs/materials.md); 0: the Panda's motors alone

collect:
  seed: 0
  test_ka: [0.002, 0.003, 0.005]   # test split: test_repetitions x these Ka values per class
  workers: 2                 # processes running a class's trials (pipeline/parallel.py); outputs do not depend on it
  # train/val tracking trials' gains: object-tuned, class, general (the paper's three), and ka_range: the class
  # gains at a Ka drawn log-uniform over test_ka's range, so that no test Ka lies outside the training gains
  gain_mix: {object: 0.3, class: 0.3, general: 0.2, ka_range: 0.2}
  # exploration trials (f_r on Y/Z held per block inside mpc.sampling, X held by mpc.kp_x: the MPC's
  # regime) added per class and split, as a fraction of its tracking trials (round half up)
  exploration: {train: 2.0, val: 2.0, test: 1.0}   # short trials (the knife moves fast): 2 per tracking trial ~ 25 % of the train blocks
  general_gains:             # "parameters that could accommodate all the classes"
    kp: [2.0, 2.0, 2.0]
    ka: [0.003, 0.003, 0.003]
    descent_rate: 0.004
    saw_amplitude: 0.015
    saw_frequency: 0.5

classes:                     # each class's trials.train / trials.val add up to the splits (paper: 34 / 15)
  banana:
    split: seen
    shape: cylinder
    size: {width: [0.030, 0.038], height: [0.030, 0.036], length: [0.10, 0.14], wall: [0.002, 0.003]}
    material: {flesh_toughness: 20.0, skin_toughness: 120.0, skin_thickness: 0.002, stiffness: 1.0e5, mu_static: 0.35, mu_kinetic: 0.25, flank_pressure: 800.0, damping: 2.0}
    gains:
      cls: {kp: [2.0, 2.0, 2.0], ka: [0.005, 0.005, 0.005], descent_rate: 0.0025, saw_amplitude: 0.010, saw_frequency: 0.4}
      object_jitter: 0.2
    trials: {train: 5, val: 2, test_repetitions: 2}
  pepper:
    split: seen
    shape: shell
    size: {width: [0.060, 0.080], height: [0.060, 0.075], length: [0.07, 0.09], wall: [0.005, 0.007]}
    material: {flesh_toughness: 150.0, skin_toughness: 850.0, skin_thickness: 0.001, stiffness: 1.1e7, mu_static: 0.8, mu_kinetic: 0.3, flank_pressure: 1500.0, damping: 3.0}
    gains:
      cls: {kp: [2.0, 2.0, 2.0], ka: [0.004, 0.004, 0.004], descent_rate: 0.003, saw_amplitude: 0.015, saw_frequency: 0.6}
      object_jitter: 0.2
    trials: {train: 5, val: 2, test_repetitions: 2}
  cucumber:
    split: seen
    shape: cylinder
    size: {width: [0.035, 0.045], height: [0.035, 0.045], length: [0.15, 0.20], wall: [0.002, 0.003]}
    material: {flesh_toughness: 125.0, skin_toughness: 450.0, skin_thickness: 0.0015, stiffness: 2.5e6, mu_static: 0.5, mu_kinetic: 0.35, flank_pressure: 2500.0, damping: 5.0}
    gains:
      cls: {kp: [2.0, 2.0, 2.0], ka: [0.004, 0.004, 0.004], descent_rate: 0.0022, saw_amplitude: 0.015, saw_frequency: 0.5}
      object_jitter: 0.2
    trials: {train: 5, val: 3, test_repetitions: 2}
  cake:
    split: seen
    shape: box
    size: {width: [0.050, 0.070], height: [0.040, 0.060], length: [0.08, 0.12], wall: [0.002, 0.003]}
    material: {flesh_toughness: 8.0, skin_toughness: 15.0, skin_thickness: 0.002, stiffness: 8.0e3, mu_static: 0.15, mu_kinetic: 0.12, flank_pressure: 100.0, damping: 1.0}
    gains:
      cls: {kp: [2.0, 2.0, 2.0], ka: [0.006, 0.006, 0.006], descent_rate: 0.0035, saw_amplitude: 0.005, saw_frequency: 0.2}
      object_jitter: 0.2
    trials: {train: 5, val: 2, test_repetitions: 2}
  eggplant:
    split: seen
    shape: cylinder
    size: {width: [0.055, 0.070], height: [0.055, 0.070], length: [0.15, 0.20], wall: [0.002, 0.003]}
    material: {flesh_toughness: 110.0, skin_toughness: 450.0, skin_thickness: 0.0015, stiffness: 1.5e6, mu_static: 0.9, mu_kinetic: 0.5, flank_pressure: 2000.0, damping: 8.0}
    gains:
      cls: {kp: [2.0, 2.0, 2.0], ka: [0.003, 0.003, 0.003], descent_rate: 0.0025, saw_amplitude: 0.020, saw_frequency: 0.7}
      object_jitter: 0.2
    trials: {train: 5, val: 2, test_repetitions: 2}
  zucchini:
    split: seen
    shape: cylinder
    size: {width: [0.035, 0.045], height: [0.035, 0.045], length: [0.15, 0.20], wall: [0.002, 0.003]}
    material: {flesh_toughness: 100.0, skin_toughness: 350.0, skin_thickness: 0.001, stiffness: 2.0e6, mu_static: 0.55, mu_kinetic: 0.4, flank_pressure: 2500.0, damping: 5.0}
    gains:
      cls: {kp: [2.0, 2.0, 2.0], ka: [0.004, 0.004, 0.004], descent_rate: 0.0022, saw_amplitude: 0.015, saw_frequency: 0.5}
      object_jitter: 0.2
    trials: {train: 5, val: 2, test_repetitions: 0}
  carrot:                    # the shared recordings' seen class (docs/materials.md: literature + replay)
    split: seen
    shape: cylinder
    size: {width: [0.025, 0.035], height: [0.025, 0.035], length: [0.10, 0.15], wall: [0.002, 0.003]}
    material: {flesh_toughness: 400.0, skin_toughness: 400.0, skin_thickness: 0.0005, stiffness: 6.0e6, mu_static: 0.5, mu_kinetic: 0.35, flank_pressure: 4000.0, damping: 5.0}
    gains:
      cls: {kp: [2.0, 2.0, 2.0], ka: [0.005, 0.005, 0.005], descent_rate: 0.002, saw_amplitude: 0.020, saw_frequency: 0.6}
      object_jitter: 0.2
    trials: {train: 4, val: 2, test_repetitions: 0}
  cheese:
    split: unseen
    shape: box
    size: {width: [0.040, 0.060], height: [0.025, 0.040], length: [0.06, 0.10], wall: [0.002, 0.003]}
    material: {flesh_toughness: 60.0, skin_toughness: 80.0, skin_thickness: 0.001, stiffness: 3.0e5, mu_static: 0.9, mu_kinetic: 0.7, flank_pressure: 3000.0, damping: 6.0}
    gains:
      cls: {kp: [2.0, 2.0, 2.0], ka: [0.004, 0.004, 0.004], descent_rate: 0.0025, saw_amplitude: 0.010, saw_frequency: 0.5}
      object_jitter: 0.2
    trials: {train: 0, val: 0, test_repetitions: 2}
  potato:
    split: unseen
    shape: cylinder
    size: {width: [0.050, 0.065], height: [0.040, 0.055], length: [0.08, 0.11], wall: [0.002, 0.003]}
    material: {flesh_toughness: 180.0, skin_toughness: 160.0, skin_thickness: 0.001, stiffness: 2.0e6, mu_static: 0.6, mu_kinetic: 0.4, flank_pressure: 4000.0, damping: 6.0}
    gains:
      cls: {kp: [2.0, 2.0, 2.0], ka: [0.003, 0.003, 0.003], descent_rate: 0.002, saw_amplitude: 0.020, saw_frequency: 0.6}
      object_jitter: 0.2
    trials: {train: 0, val: 0, test_repetitions: 2}
  lemon:
    split: unseen
    shape: cylinder
    size: {width: [0.050, 0.060], height: [0.050, 0.060], length: [0.06, 0.08], wall: [0.002, 0.003]}
    material: {flesh_toughness: 40.0, skin_toughness: 700.0, skin_thickness: 0.004, stiffness: 8.0e5, mu_static: 0.7, mu_kinetic: 0.45, flank_pressure: 3000.0, damping: 5.0}
    gains:
      cls: {kp: [2.0, 2.0, 2.0], ka: [0.003, 0.003, 0.003], descent_rate: 0.002, saw_amplitude: 0.020, saw_frequency: 0.7}
      object_jitter: 0.2
    trials: {train: 0, val: 0, test_repetitions: 2}

preprocess:
  source: trials             # preprocess reads data/<source>: trials (simulated by collect) | recordings
                             # (python -m pipeline.recordings import SRC data/recordings); the stage's DVC dependency follows
  block_size: 10             # M: 10 steps = 50 ms
  history_blocks: 5          # blocks of context before the first prediction
  max_horizon: 15            # future blocks kept per sample (0.75 s)
  recordings:
    roles: {carrot: seen, potato: unseen}
    val_fraction: 0.3
  embedding:                 # the paper's Fig. 2: t-SNE of D1 = {p, f_s} vs D2 = {p, f_s, f_r}
    trials: 24
    perplexity: 30.0
    n_iter: 3000
    sequence_blocks: 5
    max_points: 1000         # sequences embedded (deterministic subsample); t-SNE cost ~N log N

models:                      # one train/evaluate/mpc stage per variant; the paper's hyper-parameters but LSTM-lr-c's
  rnn:
    label: RNN
    arch: rnn
    lr: 1.0e-4
    weight_decay: 5.0e-4
    stages:                  # DeepMPC-style: encoder, transition, end to end
      - {lr: 1.0e-4, weight_decay: 5.0e-4, epochs: 20}
      - {lr: 1.0e-4, weight_decay: 5.0e-4, epochs: 20}
      - {lr: 1.0e-4, weight_decay: 3.0e-4, epochs: 20}
  lstm:
    label: LSTM
    arch: lstm
    lr: 2.0e-4
    weight_decay: 3.0e-4
  lstm_c:
    label: LSTM-c
    arch: lstm
    lr: 1.0e-4
    weight_decay: 2.0e-4
    curriculum: true
  lstm_lr_c:                 # lr, weight_decay, gamma: the Optuna study of docs/tuning.md (the paper's 1e-4, 3e-4, 0.5
    label: LSTM-lr-c         # decay to 6.25e-6 for the last 20 epochs; conf/paper.yaml keeps them)
    arch: lstm
    lr: 1.49e-3
    weight_decay: 2.71e-5
    gamma: 0.919
    curriculum: true
  lstm_dl:                   # beyond the paper: the damping law (Ka identified from the history) + the LSTM as a residual
    label: LSTM-DL
    arch: lstm_dl
    lr: 2.0e-4               # LSTM's row of the paper's table (same schedule: H = 5 throughout)
    weight_decay: 3.0e-4
    velocity_lag: true       # the law lags the command through the arm's velocity loop, c fitted on the train split
  lstm_next:                 # beyond the paper: the paper's LSTM given the force of the predicted block (the MPC's
    label: LSTM-next         # candidate), learnt where that force is exogenous: the exploration trials only
    arch: lstm
    lr: 2.0e-4               # LSTM's row of the paper's table (same schedule: H = 5 throughout)
    weight_decay: 3.0e-4
    pairing: next            # v_k = f_r_{k+1}: the force applied over the predicted block
    regimes: [exploration]   # on tracking trials f_r_{k+1} is feedback of the predicted positions (a leak)

train:
  seeds: [0, 1, 2]           # every variant trained and evaluated per seed: tables show mean ± std; the MPC uses the first
  horizon: 5                 # H in blocks
  epochs_per_horizon: 10
  final_epochs: 20
  batch_size: 64             # ~2 s per paper-size epoch; larger batches learn less at lr 1e-4 (docs/models.md)
  num_threads: 1             # torch threads per training process
  workers: 2                 # processes training a variant's seeds at once (results do not depend on it)
  steps_per_batch: 32        # optimizer steps per Lightning batch (its loop costs ~0.4 ms a batch); results do not depend on it
  max_train_samples: 0
  pairing: paper             # v_b of block b: paper = its own f_r (the paper's); next = f_r of the predicted block (leaks tracking feedback)
  early_stopping: true       # keep the weights of the best val_loss_h epoch at the final horizon

evaluate:
  max_horizon: 15            # MSE vs horizon on validation, 1..15 blocks (0.75 s), per block
  test_horizon: 5            # test MSE over H = 5 blocks, seen / unseen / total
  batch_size: 256            # windows per inference batch
  ranking:                   # does the model rank the MPC's candidates as the simulator does? (Spearman)
    states: 12               # decision states per role, from the test exploration trials (~4 s of simulation each, once per run)
    seed: 0                  # draws the states and their candidates

mpc:
  planner: shooting          # shooting (the paper's) | cem | mppi
  n_candidates: 25
  horizon: 5
  ka: 0.003
  kp_x: 2.0
  trials_per_class: 5
  timeout_s: 60.0
  seed: 0
  workers: 2
  cem_iterations: 3
  cem_elite: 5
  mppi_lambda: 0.01           # MPPI temperature, in cost units
  oracle: false
  baseline_tracking: true
  saw_hysteresis: 0.003      # m: a p_y reversal in contact counts after moving back this far (saw_reversals)
  cost:                      # SI units (m, N); scales explained in docs/mpc.md
    c_cut: 1.0e3
    c_cut_linear: 30.0       # per m: linear in the height above the board, its gradient does not vanish there
    c_saw: 1.0e4
    # c_v, effort: lowers the lateral force on soft classes (docs/mpc.md "How the defaults were chosen")
    c_v: 1.0e-6
    d: 0.02
    eps: 0.005
  sampling:
    fy: [-15.0, 15.0]
    fz: [0.0, 12.5]           # N: the most the arm holds at the torque limit (measured, docs/mpc.md "The force box")
    warm_start: true
    noise_std: [5.0, 5.0]
    per_block: false         # false: each candidate holds one f_r over the horizon (the paper's 25 inputs)
    strokes: 0               # of the K candidates, this many are sawing strokes (f_y reverses once)
  push:                      # the constant-push baseline (stage mpc_push): f_r = (X stiffness, 0, F), Ka = mpc.ka
    forces: [4.0, 8.0, 12.0, 16.0, 20.0]   # N; the top of sampling.fz is added
    stall_s: 10.0            # s: a knife descending less than stall_mm in this long has stalled: the trial ends ("stalled", a failure; 0 = run to mpc.timeout_s)
    stall_mm: 0.1            # mm (docs/mpc.md "The constant push")

report:
  sawing_classes: [cake, eggplant]   # Fig. 4: a soft and a stiff class
  stiff_classes: [eggplant, pepper, potato, lemon]   # a constant push should fail here, sawing must pay
  soft_classes: [cake, banana, cheese]               # some push cuts these; sawing should not pay
