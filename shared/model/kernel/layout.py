"""The layouts of a station's arrays in the kernel: the coupling's parameters ``cp`` (``E_*``), the
station's state ``st`` (``V_*``), the disturbance (``D_*``), the operator (``O_*``), the plant's kind,
the modes and the hold-reason codes. The arrays are packed by :mod:`teleop.shared.core.kernel_engine`,
which says what each mirrors."""

WAITING, RAMPING, COUPLED, HOLDING = 0.0, 1.0, 2.0, 3.0  # coupling.CouplingMode
R_TIMEOUT, R_PEER_DEAD, R_NEW_SESSION, R_STALL, R_VELOCITY, R_POSITION, R_COORDINATION, R_FAULT, R_PEER_HOLD = range(
    1, 10
)
"""Hold reasons as coupling.HOLD_CODES numbers them (the code a state message carries)."""

E_LINK_TIMEOUT = 0  # coupling (per side, ``engine_coupling``): CouplingParams and SafetyParams, s / rad
E_REARM_AFTER = 1
E_RAMP_TIME = 2
E_DERIV_SPAN = 3  # StreamDerivative's window span (s, its _span)
E_DERIV_TAU = 4
E_PEER_DQ_SENT = 5  # 1.0: peer_velocity = "sent"
E_STARTUP_TOL = 6
E_MAX_STRETCH = 7
E_HISTORY = 8  # 1.0: start = "history" (coupled from t = 0 on the peer's initial state)
E_HORIZON = 9
E_RECEIVER_TIME = 10  # 1.0: derivative_time = "receiver"
E_RATE_SPAN = 11  # the dt_s/dt estimator's window span (s)
E_COORDINATION = 12  # SafetyParams.coordination_error (rad)
E_AUTO = 13  # 1.0: recovery = "auto"
E_BACKOFF = 14
E_BACKOFF_FACTOR = 15
E_MAX_AUTO = 16
E_MAX_SAMPLES = 17  # StreamDerivative.max_samples
E_WALL = 18  # 1.0: the plant is the chain against the wall (wall_step), else the free chain (plant_step)
E_MODE_COL = 19  # column of the mode in the PEER's trace row
E_HEAD = 20  # then velocity_limit, q_min, q_max, history q, history dq, tau_prev (the hold at q0), q0, dq0 (n each)

V_MODE = 0  # the station's state (per side, in the engine)
V_ALPHA = 1
V_FRESH = 2  # _fresh_since (NaN: None)
V_TPREV = 3  # _t_prev (NaN: None)
V_RAMP = 4
V_HISTORY = 5
V_BLOCKING = 6  # a hold-reason code, 0: nothing blocks
V_LATCHED = 7
V_TRIPPED_AT = 8
V_AUTO_REARMS = 9
V_CAUSE = 10  # _latched_cause
V_OVER_SPEED = 11
V_REFUSING = 12
V_PEER_MODE = 13  # -1: none yet
V_PEER_HOLD = 14
V_PEER_DELAY = 15
V_TOP = 16  # newest accepted seq (-1: none yet)
V_NEWEST_TS = 17  # its t_sample
V_NEWEST_T = 18  # its receive time
V_PEER_DEATHS = 19  # PeerCoupling.peer_deaths
# the counters, PeerCoupling's of the names in ENGINE_STATS, in that order
V_FAULTS, V_HOLDS, V_VELOCITY_TRIPS, V_STALLS, V_IMPLAUSIBLE, V_RECEIVED, V_SUSPICIOUS = range(20, 27)
V_D_START, V_D_COUNT, V_D_FILTERED = 27, 28, 29  # the peer-velocity estimator's ring
V_R_START, V_R_COUNT, V_R_FILTERED = 30, 31, 32  # the dt_s/dt estimator's ring
V_REASONS = 33  # hold_reasons by code (10 slots)
V_PEER_WAS_ALIVE = 43
V_PEER_ALIVE = 44  # in: 0.0 once the peer's liveliness token vanished (the caller sets it before a step)
V_LAST_HOLD = 45  # the code of the last hold entered from ramping or coupled (0: none yet)
V_REARM = 46  # in: 1.0 for an operator's re-arm before this step (ReflexLatch.rearm; the step clears it)
V_TLAST = 47  # the time of the last tick (NaN: none yet), for the catch-up after missed ticks
V_SESSIONS_SEEN = 48  # PeerCoupling._sessions_seen
# the link (LinkReceiver of one stream; the caller numbers the peer's epochs as sessions 1, 2, ...)
V_SESSION, V_BASE, V_LOST_CLOSED, V_LOST, V_DUPLICATES, V_REORDERED, V_TOO_OLD = range(49, 56)
V_NEW_SESSIONS, V_SESSIONS = 56, 57
V_EXPLICIT_REARMS = 58  # ReflexLatch.explicit_rearms
V_TRIPS = 59  # ReflexLatch.counts by hold-reason code (10 slots)
V_LAST_TRIP_T = 69  # the time of the last trip (NaN: none)
V_STALE_EPOCH = 70
V_LAST_TRIP_CAUSE = 71  # the cause (hold-reason code) of the last trip, booked with V_LAST_TRIP_T
V_WINDOW = 72  # the sequence numbers received of the last SEQ_WINDOW: a ring of WINDOW_WORDS 32-bit words
SEQ_WINDOW, WINDOW_WORDS = 1024, 32
MAX_SEQ_JUMP, MAX_SEQ_RATE_HZ = 256.0, 10000.0
V_HEAD = V_WINDOW + WINDOW_WORDS  # then peer_q (n), peer_dq (n), the velocity estimate (n), the rate estimate (1)
ENGINE_STATS = ("faults", "holds", "velocity_trips", "stalls", "implausible", "received", "suspicious")
"""The counters :func:`run_scenario` leaves in its state rows, from ``V_FAULTS`` on."""


D_W, D_W0, D_PULSES, D_ON_LOCAL, D_ON_REMOTE, D_HEAD = 0, 1, 2, 3, 4, 5
"""Disturbance array (``engine_disturbance``): where w, w0 and the pulses start, whether w acts on
each side; the pulses block is [count, then (side, start, stop, torque (n)) each]."""
O_K, O_B, O_K_H, O_REPEAT, O_POINTS, O_EXTERNAL, O_HEAD = 0, 1, 2, 3, 4, 5, 6
"""Operator array (``engine_operator``): K, B, k_h, repeat_period, the number of set-points, 1.0 when
the set-point is an external operator's, then alpha (n), torque_limit (n) and each set-point (t,
q (n)); an external operator's one set-point (q (n), NaN: none) instead, written by the caller."""


PLANT_MODEL, PLANT_WALL, PLANT_EXTERNAL = 0.0, 1.0, 2.0
"""``couplings[side, E_WALL]``: the side's plant is the free chain (:func:`_plant_step`), the chain
against the wall (:func:`_wall_step`), or stepped outside the kernel (the pymunk world, between
:func:`hybrid_tick` calls)."""
