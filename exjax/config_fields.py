"""Topic, unit and meaning of every ``exjax.config.Config`` field, for the reports'
configuration tables (``exjax.report``); a test checks that every field has one. A leaf:
it imports nothing."""

LOOP, KIN, GAINS, LIMITS, INNER, ARM, UNC, INIT, ETA, PREM, SAMPLER = (
    "loop structure", "kinematic control (dig path, IK)", "gains and cost", "limits", "two-rate inner loop",
    "arm and soil model", "uncertainty the controller assumes", "initial information set",
    "Omega_eta (disturbance bound)", "premises stated for Omega_eta", "what the Monte-Carlo samples")
FIELD_INFO = dict(
    controller=(LOOP, "", "paper: CTC + min-max delta_a; ctc: without delta_a; pd: no sets"),
    structure=(LOOP, "", "single: everything at Ts; two_rate: CTC at the substep rate"),
    ts=(LOOP, "s", "control (estimator, delta_a) period"),
    n_sub=(LOOP, "", "plant substeps per control period (two-rate: the inner controller's too)"),
    integrator=(LOOP, "", "the plant's integrator over one substep: rk4, heun, midpoint, ralston3, symplectic_euler"),
    plant_steps=(LOOP, "", "integrator steps per substep under the held torque (> 1: a fine-step reference)"),
    n_dirs=(LOOP, "", "template directions of the information sets"),
    rate_strip=(LOOP, "", "two-rate: also cut each prediction by the e_dot interval of the period's 1 ms angle "
                          "samples (A61)"),
    sample_slabs=(LOOP, "", "with rate_strip: also by one slab in (e, e_dot) per chosen 1 ms sample (A62)"),
    soil_shift=(LOOP, "", "with rate_strip: the period's Omega_eta takes the soil estimate as a known shift (A71)"),
    mode=(KIN, "", "digging mode of the dig path"),
    ik_lambda=(KIN, "", "Tikhonov regularisation of the inverse kinematics"),
    kp=(GAINS, "1/s^2", "K_p per joint (boom, stick, bucket)"),
    kv=(GAINS, "1/s", "K_v per joint"),
    p11=(GAINS, "", "cost matrix P, entry (1,1), per joint"),
    p12=(GAINS, "", "cost matrix P, entry (1,2), per joint"),
    p22=(GAINS, "", "cost matrix P, entry (2,2), per joint"),
    r=(GAINS, "", "cost weight R of delta_a, per joint"),
    pd_wn=(GAINS, "rad/s", "pd controller: natural frequency, scaled by D(q0) into torque gains"),
    da_limit=(LIMITS, "rad/s^2", "|delta_a| limit (Omega_u of (17))"),
    torque_limit=(LIMITS, "N m", "torque saturation per joint in the loop"),
    torque_excess_bound=(PREM, "N m", "|command| - limit per joint (structured Omega_eta covers saturation up to it)"),
    observer_alpha=(INNER, "", "alpha of the inner alpha-beta observer"),
    observer_beta=(INNER, "", "beta of the inner alpha-beta observer"),
    observer_vel_bound=(INNER, "rad/s", "assumed bound on its velocity error (corner, envelope methods)"),
    comp_speed_eps=(INNER, "m/s", "tip speed below which the soil-force estimate fades"),
    payload_estimate=(INNER, "", "plan: payload along the desired path; estimated: along the observer's path"),
    soil_ff=(INNER, "", "direction of the CTC's soil-force estimate: estimated tip velocity (paper) or planned (A48)"),
    com_fraction=(ARM, "", "link centre of mass as a fraction of its length"),
    inertia_about=(ARM, "", "link inertia taken about"),
    friction_scale=(ARM, "", "viscous joint friction, times the default"),
    width=(ARM, "m", "bucket width b"),
    psi=(ARM, "", "ratio of normal to tangential cutting force"),
    bucket_volume=(ARM, "m^3", "bucket capacity: the payload stops at rho_s x this (0: none)"),
    payload_model=(ARM, "", "front: soil enters as the teeth cut past the cut front; speed: rho b h |v_tip| (A55)"),
    soil_contact=(ARM, "", "elastic: the cutting force builds up over contact_length of travel; fade: quasi-static "
                           "(A58)"),
    contact_length=(ARM, "m", "elastic contact: travel over which the cutting force builds up (the nominal)"),
    contact_length_spread=(SAMPLER, "", "elastic contact: each sample's length log-uniform in [nominal / this, "
                                        "nominal x this]"),
    speed_eps=(ARM, "m/s", "fade contact: tip speed over which the cutting force fades in (and the speed payload "
                           "rule's)"),
    ground_z=(ARM, "m", "ground height"),
    knots_x=(ARM, "m", "soil profile knots along x"),
    kc_range=(UNC, "N/m^2", "specific cutting resistance k_c"),
    rho_range=(UNC, "kg/m^3", "soil density rho_s"),
    noise_deg=(UNC, "deg", "angle measurement noise bound"),
    init_e_deg=(INIT, "deg", "|e| at t = 0"),
    init_edot_deg=(INIT, "deg/s", "|e_dot| at t = 0"),
    eta_method=(ETA, "", "corner | envelope | derived | structured (docs/estimator.md)"),
    eta_margin=(ETA, "", "relative inflation"),
    eta_floor=(ETA, "rad/s^2", "absolute inflation"),
    eta_window=(ETA, "periods", "+- periods the bound is maximised over"),
    eta_depth_margin=(ETA, "m", "cut depth allowed beyond the plan's (envelope)"),
    payload_factor=(ETA, "", "|D^-1| bounded over payloads up to this times the plan's"),
    payload_error=(PREM, "kg", "|true - estimated payload|"),
    payload_error_affine=(PREM, "-, kg", "(c, d): and |true - estimated payload| <= c x the true payload + d"),
    payload_speed_bound=(PREM, "m/s", "and |true - estimated payload| <= rho_max b this x the envelope depth's "
                                      "integral so far"),
    accel_bound=(PREM, "rad/s^2", "|a| per joint"),
    observer_angle_bound_deg=(PREM, "deg", "inner observer's |theta - q|"),
    observer_rate_bound_deg=(PREM, "deg/s", "inner observer's |theta_dot - q_dot|"),
    sample_range_scale=(SAMPLER, "", "true k_c, rho_s ranges widened about their middle by this factor"),
    mass_mismatch=(SAMPLER, "", "true link masses in (1 +- this) x nominal"),
    noise_sample_scale=(SAMPLER, "", "true angle noise in +- this x noise_deg"),
    init_error_sample_scale=(SAMPLER, "", "true initial error in +- this x the initial set (0: zero, the paper's Fig. "
                                          "6)"),
)
"""Per Config field: (topic, unit, meaning), for the reports' configuration tables
(tests check that every field has one)."""
