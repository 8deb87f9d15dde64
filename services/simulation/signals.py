"""Names and units of the signals a simulation produces (one source of truth, no heavy imports)."""

#: Units of every signal in a :class:`SimResult`.
SIGNAL_UNITS = {
    "t": "s", "s": "m", "curvature": "1/m", "far_curvature": "1/m", "wind_force": "N",
    "slip_angle": "rad", "yaw_rate": "rad/s", "heading_error": "rad", "lateral_offset": "m",
    "steering_angle": "rad", "steering_rate": "rad/s", "driver_torque": "N m",
    "driver_remnant": "N m", "assist_torque": "N m", "assist_command": "N m",
    "feedforward_torque": "N m", "feedback_torque": "N m", "aligning_torque": "N m",
    "lateral_offset_cg": "m", "lateral_acceleration": "m/s^2", "theta_near": "rad",
    "theta_far": "rad", "assist_limited": "1", "integral_torque": "N m",
    # the references of a law with a trajectory generator (Gamma_ref and the reference state)
    "gamma_ref": "N m", "ref_slip_angle": "rad", "ref_yaw_rate": "rad/s", "ref_heading_error": "rad",
    "ref_lateral_offset": "m", "ref_steering_angle": "rad", "ref_steering_rate": "rad/s",
}
