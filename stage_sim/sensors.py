"""Sensor read-out: noise level, resolution (quantization) and measuring range of the design's sensors.

One entry per `[[sensors]]` of the design, in that order; the values come from each sensor's type in
hardware.toml `[sensor_types]` (stage_sim.instruments: a kind's `limits()` gives the measuring range as
a displacement from the levitation set point). The sensors' bandwidth is part of the sampled plant
(plant.py); white noise is added before the read-out (systems: a seeded noise source).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .instruments import sensor_names, sensor_types


@dataclass(frozen=True)
class SensorModel:
    names: tuple  # (S,) sensor names
    noise_rms: np.ndarray  # (S,) m
    resolution: np.ndarray  # (S,) m, > 0
    low: np.ndarray  # (S,) lowest reading inside the measuring range (m, displacement)
    high: np.ndarray  # (S,)

    def read(self, y):
        """Readings clipped to the measuring range and quantized to the resolution."""
        return np.round(np.clip(y, self.low, self.high) / self.resolution) * self.resolution

    def out_of_range(self, y):
        """Boolean mask of readings outside the measuring range (same shape as y)."""
        return (y < self.low) | (y > self.high)

    def ideal(self) -> "SensorModel":
        """The same sensors without range clipping and with negligible quantization."""
        n = len(self.names)
        return SensorModel(self.names, self.noise_rms, np.full(n, 1e-15), np.full(n, -np.inf), np.full(n, np.inf))


def sensor_model(design, hardware) -> SensorModel:
    """The read-out of a design's sensors on the given hardware."""
    kinds = sensor_types(design, hardware)
    limits = np.array([k.limits() for k in kinds], float).reshape(-1, 2)
    return SensorModel(names=sensor_names(design), noise_rms=np.array([k.noise_rms for k in kinds]),
                       resolution=np.array([k.resolution for k in kinds]), low=limits[:, 0], high=limits[:, 1])
