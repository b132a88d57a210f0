# Search space of `python -m pipeline.tune train --model NAME` (docs/tuning.md).
# Keys are params dotted keys; {model} is the variant's name.  Objective: the validation
# MSE at H = train.horizon (normalized units), minimized; unpromising trials are pruned
# on the per-epoch validation loss at H (val_loss_h) through Lightning.
direction: minimize
n_trials: 30                 # default of --n-trials: finished trials in the study, in total
sampler: {n_startup_trials: 8}          # optuna.samplers.TPESampler options (seed: --seed)
pruner: {type: median, n_startup_trials: 4, n_warmup_steps: 2}   # median|percentile|successive_halving|hyperband|none
budget: {}                   # params overrides for every trial, e.g. {train.final_epochs: 10}
space:                       # LSTM variants (lstm, lstm_c, lstm_lr_c)
  models.{model}.lr: {type: float, low: 1.0e-5, high: 3.0e-3, log: true}
  models.{model}.weight_decay: {type: float, low: 1.0e-6, high: 1.0e-2, log: true}
  models.{model}.gamma: {type: float, low: 0.1, high: 1.0, if_set: true}   # only variants with lr decay
arch:
  rnn:                       # the RNN trains in three stages, each with its own Adam settings
    models.{model}.stages.0.lr: {type: float, low: 1.0e-5, high: 3.0e-3, log: true}
    models.{model}.stages.0.weight_decay: {type: float, low: 1.0e-6, high: 1.0e-2, log: true}
    models.{model}.stages.1.lr: {type: float, low: 1.0e-5, high: 3.0e-3, log: true}
    models.{model}.stages.1.weight_decay: {type: float, low: 1.0e-6, high: 1.0e-2, log: true}
    models.{model}.stages.2.lr: {type: float, low: 1.0e-5, high: 3.0e-3, log: true}
    models.{model}.stages.2.weight_decay: {type: float, low: 1.0e-6, high: 1.0e-2, log: true}
