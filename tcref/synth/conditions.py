"""The six conditions (time of day and weather) a traversal can be rendered under.

A condition is a handful of numbers that ``tcref.synth.shading`` turns into light:
a sun (direction in the world frame, x east, y north, z up; colour), a sky-dome
ambient light, fog, the lights that are on (street lamps, lit windows, headlights),
wet or snowy surfaces, and the camera's exposure and sensor noise. Colours are
linear RGB; a colour temperature is noted beside each light.

Between conditions the light's direction, intensity and colour temperature all change,
so raw pixel intensities of the same place differ strongly (day vs night most of all),
while the geometry stays the same: the situation the paper's learned features address.
"""

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Condition:
    name: str
    description: str  # in words, for the dataset's README
    sun_azimuth: float  # deg, from east (+x) towards north (+y)
    sun_elevation: float  # deg above the horizon; <= 0: no sun
    sun_colour: tuple  # linear RGB irradiance of direct sunlight
    ambient: tuple  # linear RGB irradiance of the sky dome on an upward surface
    sky_zenith: tuple  # linear RGB radiance of the sky straight up
    sky_horizon: tuple  # ... and at the horizon
    clouds: float  # 0 clear .. 1 fully overcast
    visibility: float  # m, distance at which fog leaves 1/e of the light
    fog_colour: tuple  # linear RGB the fog fades to
    lamps: float  # street-lamp intensity (0: off)
    windows_lit: float  # fraction of windows lit from inside
    headlights: float  # intensity of car headlights, ours included (0: off)
    wet: float  # 0 dry .. 1 wet road (darker, reflects the sky at grazing angles)
    snow: float  # 0 .. 1 snow on upward-facing surfaces
    exposure: float  # camera gain before tone mapping
    noise: float  # std of the sensor noise in [0, 1] image units

    @property
    def sun_direction(self):
        """Unit vector (3,) towards the sun in the world frame, or ``None`` without a sun."""
        if self.sun_elevation <= 0:
            return None
        az, el = np.radians(self.sun_azimuth), np.radians(self.sun_elevation)
        return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


CONDITIONS = {c.name: c for c in [
    Condition("sunny", "high sun from the south-east, hard cast shadows, blue sky (~5500 K)",
              sun_azimuth=140, sun_elevation=42, sun_colour=(2.6, 2.4, 2.1),  # ~5500 K
              ambient=(0.42, 0.52, 0.72), sky_zenith=(0.16, 0.34, 0.80), sky_horizon=(0.62, 0.76, 0.95),
              clouds=0.15, visibility=600, fog_colour=(0.70, 0.80, 0.95), lamps=0, windows_lit=0,
              headlights=0, wet=0, snow=0, exposure=0.75, noise=0.004),
    Condition("overcast", "no sun, bright diffuse sky light, grey clouds (~6500 K)",
              sun_azimuth=0, sun_elevation=0, sun_colour=(0, 0, 0),
              ambient=(1.05, 1.08, 1.15), sky_zenith=(0.72, 0.74, 0.78), sky_horizon=(0.86, 0.87, 0.89),
              clouds=0.9, visibility=300, fog_colour=(0.80, 0.81, 0.83), lamps=0, windows_lit=0.02,
              headlights=0, wet=0, snow=0, exposure=1.0, noise=0.004),  # ~6500 K
    Condition("dusk", "low orange sun from the west (~2500 K), long shadows, lamps, some lit windows, headlights",
              sun_azimuth=-60, sun_elevation=5, sun_colour=(1.7, 0.72, 0.28),  # ~2500 K
              ambient=(0.11, 0.10, 0.19), sky_zenith=(0.08, 0.09, 0.26), sky_horizon=(0.95, 0.45, 0.2),
              clouds=0.35, visibility=350, fog_colour=(0.55, 0.35, 0.28), lamps=0.5, windows_lit=0.25,
              headlights=0.6, wet=0, snow=0, exposure=1.1, noise=0.008),
    Condition("night", "street lamps (sodium, ~2000 K), lit windows, headlights (ours lights the road ahead), "
              "strong sensor noise",
              sun_azimuth=0, sun_elevation=0, sun_colour=(0, 0, 0),
              ambient=(0.003, 0.0035, 0.006), sky_zenith=(0.001, 0.0015, 0.005), sky_horizon=(0.02, 0.016, 0.02),
              clouds=0.2, visibility=500, fog_colour=(0.01, 0.009, 0.01), lamps=1.0,  # sodium, ~2000 K
              windows_lit=0.45, headlights=0.8, wet=0, snow=0, exposure=1.0, noise=0.03),
    Condition("rain", "dim diffuse light, fog (visibility 55 m), a wet road mirroring the sky, headlights",
              sun_azimuth=0, sun_elevation=0, sun_colour=(0, 0, 0),  # ~7500 K
              ambient=(0.30, 0.33, 0.38), sky_zenith=(0.24, 0.26, 0.29), sky_horizon=(0.33, 0.35, 0.38),
              clouds=1.0, visibility=55, fog_colour=(0.30, 0.32, 0.35), lamps=0.3, windows_lit=0.12,
              headlights=0.6, wet=1.0, snow=0, exposure=1.1, noise=0.008),
    Condition("snow", "snow on the ground and on every upward surface, frosted trees, slush and tyre tracks, "
              "weak sun, light fog",
              sun_azimuth=210, sun_elevation=18, sun_colour=(0.55, 0.55, 0.58),  # weak, ~7000 K
              ambient=(0.78, 0.83, 0.92), sky_zenith=(0.70, 0.74, 0.82), sky_horizon=(0.88, 0.90, 0.93),
              clouds=0.7, visibility=140, fog_colour=(0.84, 0.86, 0.90), lamps=0, windows_lit=0.05,
              headlights=0.3, wet=0.3, snow=1.0, exposure=0.85, noise=0.005),
]}
