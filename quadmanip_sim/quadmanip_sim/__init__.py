"""quadmanip_sim: Plant simulator: integrator, actuators, sensors, wind, contact, scheduled events (core) and the 1 kHz plant node."""
