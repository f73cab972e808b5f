"""quadmanip_estimation: FTRLS contact-force and environment-impedance estimator (core) and its node."""
