"""The numbers the paper prints (Lucia et al., towing kite), in one place.

These are reference values the reproduction is compared with, never results of ours: Table II's eight
columns, the figures of §VI-C (the backoff and the noise study) and of §VI-D (the microcontroller). Every
module that shows a paper value beside ours imports it from here.
"""

from __future__ import annotations

from typing import Any

#: Table II, its eight columns, all at measurement noise σ = :data:`NOISE_STD`. ``eta`` is ``"zero"``
#: (η = 0) or ``"backoff"`` (the paper's η = 5 m; matched by any η > 0). Values: thrust avg. [kN],
#: violation avg. [m], violation max. [m].
TABLE2: tuple[dict[str, Any], ...] = (
    {"method": "rnmpc", "eta": "zero", "t_c_ms": 150,
     "thrust_avg_kN": 224.44, "violation_avg_m": 2.621e-3, "violation_max_m": 2.499},
    {"method": "nn", "eta": "zero", "t_c_ms": 150,
     "thrust_avg_kN": 226.85, "violation_avg_m": 1.001e-3, "violation_max_m": 1.177},
    {"method": "nn", "eta": "zero", "t_c_ms": 100,
     "thrust_avg_kN": 226.97, "violation_avg_m": 1.669e-3, "violation_max_m": 1.799},
    {"method": "nn", "eta": "zero", "t_c_ms": 50,
     "thrust_avg_kN": 227.05, "violation_avg_m": 1.110e-3, "violation_max_m": 2.419},
    {"method": "rnmpc", "eta": "backoff", "t_c_ms": 150,
     "thrust_avg_kN": 221.59, "violation_avg_m": 0.0, "violation_max_m": 0.0},
    {"method": "nn", "eta": "backoff", "t_c_ms": 150,
     "thrust_avg_kN": 221.59, "violation_avg_m": 0.0, "violation_max_m": 0.0},
    {"method": "nn", "eta": "backoff", "t_c_ms": 100,
     "thrust_avg_kN": 222.19, "violation_avg_m": 0.0, "violation_max_m": 0.0},
    {"method": "nn", "eta": "backoff", "t_c_ms": 50,
     "thrust_avg_kN": 223.05, "violation_avg_m": 0.0, "violation_max_m": 0.0},
)

#: Measurement-noise standard deviation of all of Table II's columns [rad].
NOISE_STD = 0.01

#: Numbers of the paper's text, §VI-C (verification, noise) and §VI-D (embedded).
TEXT: dict[str, Any] = {
    "sweep_runs": 100,                 # §VI-C: 100 runs with η ~ U[0, 10]
    "sweep_window_s": 20.0,            # §VI-C: one cycle ≈ 20 s
    "eta_sat_m": 4.7,                  # §VI-C
    "eta_m": 5.0,                      # §VI-C: the chosen backoff
    "test_runs": 60,                   # Table II: 60 simulations per column
    "noise_low_thrust_change_pct": 0.4,    # §VI-C: +0.4 % thrust at σ = 0.001
    "noise_high_thrust_change_pct": -2.7,  # §VI-C: −2.7 % thrust at σ = 0.03
    "noise_low_std": 0.001,
    "noise_high_std": 0.03,
    "footprint_kB": 51.32,             # §VI-D: EKF + network + communication
    "ekf_ms": 23.84,                   # §VI-D, at 89 MHz
    "nn_ms": 6.02,                     # §VI-D, at 89 MHz
    "slack_ms_at_50ms": 20.14,         # §VI-D: buffer at t_c = 0.05 s
    "clock_MHz": 89.0,                 # §VI-D: ARM Cortex-M3
    "ram_kB": 96, "flash_kB": 512,     # §VI-D: the microcontroller
}

#: The footprint of §VI-D in bytes (1 kB = 1000 B, as the paper's 51.32 kB).
FOOTPRINT_BYTES = 51_320
#: The microcontroller's clock (§VI-D) [Hz].
CLOCK_HZ = 89e6
#: The real-time check of §VI-D is made at t_c = 50 ms (20.14 ms slack) [ms].
SLACK_PERIOD_MS = 50.0

#: The EKF tuning of §V: per-step process-noise variances Q of [θ, φ, ψ, E0, v0], measurement variances R of
#: [θ, φ] [rad²], initial covariance P0, and the estimator step t_e [s].
EKF: dict[str, Any] = {"Q": [0.001, 0.001, 0.05, 0.005, 1.0], "R": [0.01, 0.01], "P0": [0.01, 0.01, 0.01, 0.1, 0.2],
                       "t_e": 0.05}
