"""Controllers: functions of (model, parameters, state, inputs, t, dt); no clock, no I/O."""
