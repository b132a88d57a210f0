# Search space of `python -m pipeline.tune mpc --model NAME` (docs/tuning.md).
# Objective: closed-loop trials with the trained models/NAME (its first seed) on the seen
# classes only (never cheese, potato, lemon: pipeline.tune.objectives.seen_classes);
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
  # SI units as in params.yaml (docs/mpc.md "How the defaults were chosen"); the force box
  # (mpc.sampling.fz) is the arm's measured capacity, not a weight: never tuned
  mpc.cost.c_cut: {type: float, low: 10.0, high: 1.0e5, log: true}
  mpc.cost.c_cut_linear: {type: float, low: 1.0, high: 1.0e3, log: true}
  mpc.cost.c_saw: {type: float, low: 100.0, high: 1.0e6, log: true}
  mpc.cost.c_v: {type: float, low: 1.0e-7, high: 1.0e-3, log: true}
  mpc.cost.d: {type: float, low: 0.012, high: 0.04}    # sawing half-range; must stay > eps (<= 0.01)
  mpc.cost.eps: {type: float, low: 0.0, high: 0.01}
  mpc.sampling.strokes: {type: int, low: 0, high: 12}
