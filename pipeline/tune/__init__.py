"""Optuna studies on the project's own code: training hyper-parameters (``train``) and MPC
cost weights (``mpc``); see ``docs/tuning.md``."""
