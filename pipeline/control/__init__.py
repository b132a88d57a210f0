"""The low-level control laws the trials use: the damping law ``u = Ka (f_s - f_r)`` and
the reference force (damping.py), the sawing + descent desired trajectory (trajectory.py).
The MPC is :mod:`pipeline.mpc`, a layer above the models."""
