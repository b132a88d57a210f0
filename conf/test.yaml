# Small profile for tests and CI, merged on top of params.yaml (see pipeline.config.load_params).
# Few, short trials; one epoch per horizon; two closed-loop trials on two classes.
sim:
  collect_timeout_s: 6.0
collect:
  test_ka: [0.003]
  exploration: {train: 1.0, val: 1.0, test: 1.0}
classes:
  banana: {trials: {train: 1, val: 1, test_repetitions: 1}}
  pepper: {trials: {train: 1, val: 0, test_repetitions: 0}}
  cucumber: {trials: {train: 1, val: 0, test_repetitions: 0}}
  cake: {trials: {train: 1, val: 1, test_repetitions: 1}}
  eggplant: {trials: {train: 1, val: 1, test_repetitions: 0}}
  zucchini: {trials: {train: 1, val: 0, test_repetitions: 0}}
  carrot: {trials: {train: 0, val: 0, test_repetitions: 0}}
  cheese: {trials: {test_repetitions: 1}}
  potato: {trials: {test_repetitions: 0}}
  lemon: {trials: {test_repetitions: 0}}
preprocess:
  embedding: {trials: 6, n_iter: 250, perplexity: 5.0, max_points: 200}
models:
  rnn:
    stages:
      - {lr: 1.0e-4, weight_decay: 5.0e-4, epochs: 1}
      - {lr: 1.0e-4, weight_decay: 5.0e-4, epochs: 1}
      - {lr: 1.0e-4, weight_decay: 3.0e-4, epochs: 1}
train:
  horizon: 2
  epochs_per_horizon: 1
  final_epochs: 1
  batch_size: 32
evaluate:
  max_horizon: 4
  test_horizon: 2
  ranking: {states: 2}
mpc:
  horizon: 2
  trials_per_class: 1
  timeout_s: 3.0
  workers: 1
