# The paper's protocol: tracking-controller data only with its three kinds of gains, the
# full schedule's last weights (no best-validation selection), the paper's hyper-parameter table.
collect:
  exploration: {train: 0.0, val: 0.0, test: 0.0}
  gain_mix: {object: 0.4, class: 0.4, general: 0.2, ka_range: 0.0}   # the paper's three kinds of gains
train:
  pairing: paper
  early_stopping: false
models:
  lstm_next: null            # it learns from exploration trials only, which the paper's protocol does not have
  lstm_lr_c: {lr: 1.0e-4, weight_decay: 3.0e-4, gamma: 0.5}   # the paper's row (params.yaml: the Optuna study's)
