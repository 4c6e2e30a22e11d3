"""Sensors as the hardware delivers them: sampled, quantised, noisy.

The paper's rig has a low-accuracy knee encoder, a force sensor between hand and shank and
two pressure transducers, sampled every ts = 10 ms; velocity comes from a backward difference
plus filter.  Noise is drawn from a ``numpy.random.Generator`` passed in, so the same seed
gives the same readings bit for bit.
"""

from __future__ import annotations

import math

import numpy as np

from .measurement import Measurement
from .params import SensorParams


class SensorSuite:
    """Turns ground-truth plant quantities into a :class:`Measurement` once per sample."""

    def __init__(self, params: SensorParams, rng: np.random.Generator) -> None:
        self.params = params
        self.rng = rng
        self._res = params.encoder_resolution_rad
        # First-order low-pass after the backward difference, exact discretisation at ts.
        self._a = math.exp(-2.0 * math.pi * params.velocity_filter_hz * params.sample_time_s)
        self._q_prev = 0.0
        self._v = 0.0

    def quantise(self, q_rad: float) -> float:
        """Encoder reading: nearest count [rad]."""
        return round(q_rad / self._res) * self._res

    def reset(self, q_rad: float) -> None:
        """Start at rest at ``q_rad`` (velocity estimate 0)."""
        self._q_prev = self.quantise(q_rad)
        self._v = 0.0

    def measure(self, t_s: float, q_rad: float, f_hm_nm: float, p1_pa: float, p2_pa: float) -> Measurement:
        p = self.params
        qm = self.quantise(q_rad)
        v_raw = (qm - self._q_prev) / p.sample_time_s
        self._v = self._a * self._v + (1.0 - self._a) * v_raw
        self._q_prev = qm
        noise = self.rng.standard_normal(3)
        return Measurement(
            t_s=t_s,
            q_rad=qm,
            qdot_rad_s=self._v,
            f_hm_nm=f_hm_nm + p.force_noise_nm * noise[0],
            p1_pa=p1_pa + p.pressure_noise_pa * noise[1],
            p2_pa=p2_pa + p.pressure_noise_pa * noise[2],
        )
