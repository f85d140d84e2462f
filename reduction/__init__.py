"""reduction: MCAP -> calibrated voltages -> six-DOF motion and loads -> repeat averages ->
threshold -> symmetry adjustment -> stiffness; hands the result to :mod:`knee_model`."""
