# Search space of `python -m pipeline.tune calibrate --object CLASS` (docs/materials.md).
# Objective: replay every imported recording of the class (data/recordings/CLASS/)
# with the trial's material constants; the mean over recordings of
# rmse_f_z / real peak f_z + rmse_p_z / real Z travel (force and descent over time).
# Bounds: the published ranges of firm plant tissue (toughness 50-500 J/m^2, E 1-10 MPa).
direction: minimize
n_trials: 20
sampler: {n_startup_trials: 6}
pruner: {type: none}
space:
  classes.{object}.material.flesh_toughness: {type: float, low: 50.0, high: 500.0, log: true}
  classes.{object}.material.flank_pressure: {type: float, low: 1000.0, high: 8000.0, log: true}
  classes.{object}.material.mu_kinetic: {type: float, low: 0.2, high: 0.45}   # <= every class's mu_static
