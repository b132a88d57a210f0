# Search space of `python -m pipeline.tune mpc --model NAME` (docs/tuning.md).
# Objective: closed-loop trials with the trained models/NAME on the seen classes only;
# the mean over trials of the time to cut, a failed trial (timeout, torque limit, ...)
# counting mpc.timeout_s x failure_penalty.  Never the MPC cost itself.
direction: minimize
n_trials: 20
sampler: {n_startup_trials: 6}
pruner: {type: none}         # one closed-loop evaluation per trial: nothing to prune on
objective: {failure_penalty: 2.0}
budget:                      # cost of one trial
  mpc.trials_per_class: 2
space:
  # SI units as in params.yaml (defaults c_cut 1e3, c_saw 1e4, c_v 1e-7; docs/mpc.md)
  mpc.cost.c_cut: {type: float, low: 10.0, high: 1.0e5, log: true}
  mpc.cost.c_saw: {type: float, low: 100.0, high: 1.0e6, log: true}
  mpc.cost.c_v: {type: float, low: 1.0e-9, high: 1.0e-5, log: true}
  mpc.cost.d: {type: float, low: 0.012, high: 0.04}    # sawing half-range; must stay > eps (<= 0.01)
  mpc.cost.eps: {type: float, low: 0.0, high: 0.01}
