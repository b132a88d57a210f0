# The pipeline: params.yaml -> sim trials -> blocks -> models -> predictions / closed loop -> report.
# Each stage lists its own code and exactly the params it reads.
plots:
  - mse_vs_horizon:           # one figure, every variant + the baseline (a new variant: add its line)
      template: linear
      x: horizon
      y:
        plots/evaluate/rnn.csv: mse_mm2
        plots/evaluate/lstm.csv: mse_mm2
        plots/evaluate/lstm_c.csv: mse_mm2
        plots/evaluate/lstm_lr_c.csv: mse_mm2
        plots/evaluate/lstm_dl.csv: mse_mm2
        plots/evaluate/const_velocity.csv: mse_mm2
        plots/evaluate/damping_law.csv: mse_mm2
      title: Validation MSE of the relative displacements vs horizon (per block)
      x_label: horizon (blocks of 50 ms)
      y_label: MSE (mm^2)
  - training_curves:          # train and validation loss per epoch, every variant (first seed)
      template: linear
      x: epoch
      y:
        plots/train/rnn.csv: [train_loss, val_loss]
        plots/train/lstm.csv: [train_loss, val_loss]
        plots/train/lstm_c.csv: [train_loss, val_loss]
        plots/train/lstm_lr_c.csv: [train_loss, val_loss]
        plots/train/lstm_dl.csv: [train_loss, val_loss]
      title: Training curves (val_loss at the current curriculum horizon)
      x_label: epoch
      y_label: MSE (normalised)
  - plots/embedding.png

stages:
  collect:
    foreach: ${classes}
    do:
      cmd: python stages/collect.py ${key}
      deps:
        - stages/collect.py
        - pipeline/config.py
        - pipeline/sim
        - pipeline/control/damping.py
        - pipeline/control/trajectory.py
        - pipeline/data/trial.py
        - pipeline/data/collect.py
        - pipeline/data/exploration.py
        - pipeline/parallel.py
      params:
        - classes.${key}
        - sim
        - collect
        - mpc.sampling         # exploration trials: f_r drawn inside the MPC's box
        - mpc.kp_x             # ... with X held by the MPC's set-point stiffness
        - preprocess.block_size  # ... held per block of M steps
      outs:
        - data/trials/${key}

  preprocess:
    cmd: python stages/preprocess.py
    deps:
      - stages/preprocess.py
      - pipeline/config.py
      - pipeline/data
      - pipeline/evaluation/embedding.py
      - data/trials
    params:
      - preprocess
      - seed                 # t-SNE random_state, recordings' train/val draw
      - sim.control_hz       # every trial must be sampled at the control period
    outs:
      - data/blocks
      - plots/embedding.png
    metrics:
      - metrics/embedding.json

  train:
    foreach: ${models}
    do:
      cmd: python stages/train.py ${key}
      deps:
        - stages/train.py
        - pipeline/config.py
        - pipeline/models
        - pipeline/data/datasets.py
        - pipeline/data/blocks.py
        - data/blocks
      params:
        - models.${key}
        - train
        - preprocess.history_blocks
        - preprocess.block_size
        - sim.control_hz       # lstm_dl integrates the damping law at the control period
      outs:
        - models/${key}
      plots:
        - plots/train/${key}.csv:   # a stage plot takes one y; both curves: top-level training_curves
            x: epoch
            y: val_loss

  ranking:                   # decision states + simulator costs of the MPC's candidates (shared by evaluate)
    cmd: python stages/ranking.py
    deps:
      - stages/ranking.py
      - pipeline/evaluation/ranking.py
      - pipeline/control
      - pipeline/sim
      - pipeline/config.py
      - pipeline/data/trial.py
      - data/trials
    params:
      - evaluate.ranking
      - mpc
      - sim
      - classes
      - preprocess.block_size
      - preprocess.history_blocks
    outs:
      - data/ranking

  evaluate:
    foreach: ${models}
    do:
      cmd: python stages/evaluate.py ${key}
      deps:
        - stages/evaluate.py
        - pipeline/evaluation/horizon.py
        - pipeline/evaluation/ranking.py
        - pipeline/control/cost.py
        - pipeline/control/mpc.py
        - pipeline/models
        - pipeline/data/datasets.py
        - pipeline/data/normalise.py
        - data/blocks
        - data/ranking
        - models/${key}
      params:
        - evaluate
        - mpc.cost
        - preprocess.history_blocks
        - preprocess.block_size
        - sim.control_hz
        - train.seeds
        - train.num_threads
      metrics:
        - metrics/evaluate/${key}.json
      plots:
        - plots/evaluate/${key}.csv:
            x: horizon
            y: mse_mm2

  evaluate_baseline:
    cmd: python stages/evaluate.py --baseline const_velocity
    deps:
      - stages/evaluate.py
      - pipeline/evaluation/horizon.py
      - pipeline/evaluation/ranking.py
      - pipeline/control/cost.py
      - pipeline/control/mpc.py
      - pipeline/data/datasets.py
      - pipeline/data/normalise.py
      - data/blocks
      - data/ranking
    params:
      - evaluate
      - mpc.cost
      - preprocess.history_blocks
      - preprocess.block_size
      - sim.control_hz
    metrics:
      - metrics/evaluate/const_velocity.json
    plots:
      - plots/evaluate/const_velocity.csv:
          x: horizon
          y: mse_mm2

  evaluate_damping_law:      # the physics prior: u = Ka (f_s - f_r) with the trial's Ka, f_s held
    cmd: python stages/evaluate.py --baseline damping_law
    deps:
      - stages/evaluate.py
      - pipeline/evaluation/horizon.py
      - pipeline/evaluation/ranking.py
      - pipeline/models/damping_law.py
      - pipeline/control/cost.py
      - pipeline/control/mpc.py
      - pipeline/data/datasets.py
      - pipeline/data/normalise.py
      - data/blocks
      - data/ranking
    params:
      - evaluate
      - mpc.cost
      - preprocess.history_blocks
      - preprocess.block_size
      - sim.control_hz
    metrics:
      - metrics/evaluate/damping_law.json
    plots:
      - plots/evaluate/damping_law.csv:
          x: horizon
          y: mse_mm2

  mpc:
    foreach: ${models}
    do:
      cmd: python stages/mpc.py ${key}
      deps:
        - stages/mpc.py
        - pipeline/control
        - pipeline/sim
        - pipeline/models
        - pipeline/evaluation/closed_loop.py
        - pipeline/evaluation/sawing.py
        - pipeline/config.py
        - pipeline/data/blocks.py
        - pipeline/data/normalise.py
        - pipeline/data/collect.py
        - data/blocks/stats.json
        - models/${key}
      params:
        - mpc
        - sim
        - classes
        - preprocess.history_blocks
        - preprocess.block_size
        - train.num_threads
        - train.seeds
      metrics:
        - metrics/mpc/${key}.json
      outs:
        - plots/mpc/${key}

  mpc_baseline:
    cmd: python stages/mpc.py --baseline tracking
    deps:
      - stages/mpc.py
      - pipeline/control
      - pipeline/sim
      - pipeline/evaluation/closed_loop.py
      - pipeline/evaluation/sawing.py
      - pipeline/config.py
      - pipeline/data/collect.py
      - pipeline/data/trial.py
    params:
      - mpc
      - sim
      - classes
      - collect.general_gains
      - preprocess.block_size
    metrics:
      - metrics/mpc/tracking.json
    outs:
      - plots/mpc/tracking

  mpc_push:
    cmd: python stages/mpc.py --baseline push
    deps:
      - stages/mpc.py
      - pipeline/control/damping.py
      - pipeline/sim
      - pipeline/evaluation/closed_loop.py
      - pipeline/config.py
      - pipeline/data/collect.py
    params:
      - mpc.push
      - mpc.ka
      - mpc.kp_x
      - mpc.seed
      - mpc.trials_per_class
      - mpc.timeout_s
      - mpc.workers
      - mpc.sampling.fz
      - mpc.horizon
      - mpc.cost
      - sim
      - classes
      - preprocess.block_size
    metrics:
      - metrics/mpc/push.json
    outs:
      - plots/mpc/push
  mpc_damping_law:
    cmd: python stages/mpc.py --baseline damping_law
    deps:
      - stages/mpc.py
      - pipeline/control
      - pipeline/sim
      - pipeline/models/damping_law.py
      - pipeline/models/rollout.py
      - pipeline/evaluation/closed_loop.py
      - pipeline/evaluation/sawing.py
      - pipeline/config.py
      - pipeline/data/blocks.py
      - pipeline/data/normalise.py
      - pipeline/data/collect.py
      - data/blocks/stats.json
    params:
      - mpc
      - sim
      - classes
      - preprocess.history_blocks
      - preprocess.block_size
      - train.num_threads
    metrics:
      - metrics/mpc/damping_law.json
    outs:
      - plots/mpc/damping_law

  report:
    cmd: python stages/report.py
    deps:
      - stages/report.py
      - pipeline/evaluation/report.py
      - pipeline/evaluation/figures.py
      - data/blocks/meta.json
      - metrics
      - plots
    params:
      - seed
      - train
      - models
      - evaluate
      - preprocess.history_blocks
      - preprocess.block_size
      - report
    outs:
      - reports
