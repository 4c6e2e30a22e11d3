"""Sensor model: quantisation, velocity filter and the block-drawn noise."""

from __future__ import annotations

import math

import numpy as np

from exo_mj.params import SensorParams
from exo_mj.sensors import NOISE_BLOCK, SensorSuite


def test_block_drawn_noise_equals_one_draw_per_sample():
    """Noise comes in blocks of NOISE_BLOCK samples; over 2.5 blocks the readings must equal,
    bit for bit (tolerance 0), those of one standard_normal(3) draw per sample."""
    p = SensorParams()
    suite = SensorSuite(p, np.random.default_rng(42))
    suite.reset(0.1)
    ref = np.random.default_rng(42)
    for k in range(int(2.5 * NOISE_BLOCK)):
        m = suite.measure(k * p.sample_time_s, 0.1, 1.0, 2e6, 1.5e6)
        n = ref.standard_normal(3)
        assert m.f_hm_nm == 1.0 + p.force_noise_nm * n[0]
        assert (m.p1_pa, m.p2_pa) == (2e6 + p.pressure_noise_pa * n[1], 1.5e6 + p.pressure_noise_pa * n[2])


def test_quantisation_and_velocity_filter():
    """The angle is the nearest encoder count (error ≤ half a count); a constant-velocity ramp
    makes the filtered estimate converge to the ramp speed (within one count per sample
    over ts, after 20 filter time constants)."""
    p = SensorParams(force_noise_nm=0.0, pressure_noise_pa=0.0)
    suite = SensorSuite(p, np.random.default_rng(0))
    res = p.encoder_resolution_rad
    suite.reset(0.0)
    v = 0.5  # rad/s
    n = int(20 / (2 * math.pi * p.velocity_filter_hz) / p.sample_time_s) + 1
    for k in range(1, n + 1):
        q = v * k * p.sample_time_s
        m = suite.measure(k * p.sample_time_s, q, 0.0, 1e6, 1e6)
        assert abs(m.q_rad - q) <= 0.5 * res + 1e-15
    assert abs(m.qdot_rad_s - v) <= res / p.sample_time_s
