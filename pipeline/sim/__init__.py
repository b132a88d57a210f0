"""The pybullet cutting simulator: Panda + knife on a F/T-sensed joint, the force law, trials.

``CuttingEnv`` (env.py) is the control-step interface; the trials driven through it (tracking,
exploration, replay) live in :mod:`pipeline.data`; ``python -m pipeline.sim trial ...`` runs one
from the shell.
"""

from pipeline.sim.env import CuttingEnv, Observation, SimState
from pipeline.sim.objects import sample_size

__all__ = ["CuttingEnv", "Observation", "SimState", "sample_size"]
