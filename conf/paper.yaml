# The paper's protocol: tracking-controller data only, the full schedule's last weights
# (no best-validation selection). The hyper-parameter table in params.yaml is the paper's.
collect:
  exploration: {train: 0.0, val: 0.0, test: 0.0}
train:
  pairing: paper
  early_stopping: false
models:
  lstm_next: null            # it learns from exploration trials only, which the paper's protocol does not have
