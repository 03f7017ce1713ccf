"""The NMPC's prediction model (RK4 over t_c) against an accurate integration."""

import numpy as np
import yaml

from towkite.model import KiteModel

CONFIG = yaml.safe_load(open("config/config.yaml"))


def test_configured_rk4_prediction_error_is_far_below_the_measurement_noise():
    model = KiteModel()
    t_c, substeps = CONFIG["nmpc"]["t_c"], CONFIG["nmpc"]["rk4_substeps"]
    coarse = model.rk4_step(t_c, substeps)
    reference = model.rk4_step(t_c, 400)
    rng = np.random.default_rng(1)
    worst = 0.0
    for _ in range(300):
        x = [rng.uniform(0.3, 1.3), rng.uniform(-1.2, 1.2), rng.uniform(-np.pi, np.pi)]
        u, E0, v0 = rng.uniform(-10, 10), rng.choice([4.0, 6.0]), rng.choice([7.0, 13.0])
        worst = max(worst, float(np.abs(np.asarray(coarse(x, u, E0, v0) - reference(x, u, E0, v0))).max()))
    # one controller step over the whole uncertainty box: below 1e-6 rad, 1e-4 of the noise σ = 0.01 rad
    assert worst < 1e-6
    assert worst > 0.0  # the coarse scheme is a different integration, not the reference itself
