"""Towing-kite robust NMPC, its deep-learning approximation, statistical backoff verification and firmware.

Reproduction of Lucia et al., "Learning-based approximation of robust nonlinear predictive control with
state estimation applied to a towing kite". See ``config/README.md#decisions`` for every decision the paper leaves open.
"""

__version__ = "0.1.0"
