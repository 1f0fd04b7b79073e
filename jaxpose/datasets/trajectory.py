"""Flight-like relative poses, a stand-in for the PRISMA flight data behind the paper's imitation-25 set.

The paper rendered 25 poses from PRISMA flight-dynamics products, which are not public. This module simulates
what such data look like: a servicer on a passively safe relative orbit about the target (Hill-Clohessy-Wiltshire
closed-form motion in the target's LVLH frame), a target tumbling slowly about a fixed body axis, and a camera
that points at the target with small pointing errors and an arbitrary roll, so that the target is near but not
exactly at the image centre. The defaults give ranges of about 8 to 11 m.

LVLH: x radial (away from Earth), y along-track, z orbit normal; the target sits at the origin.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = ["HCWOrbit", "hcw_positions", "flight_like_poses"]

MU_EARTH = 3.986004418e14  # m^3 / s^2


@dataclass(frozen=True)
class HCWOrbit:
    """Parameters of the simulated rendezvous (SI units, degrees for angles).

    The HCW bounded solution is ``x = A sin(nt + a)``, ``y = 2 A cos(nt + a)``, ``z = B sin(nt + a)``: an
    along-track ellipse twice as long as it is high, tilted out of plane, never crossing the target's path.
    With ``A = 5.6`` and ``B = 6.0`` the range runs between 8.2 and 11.2 m.
    """

    altitude_m: float = 700e3  # PRISMA's orbit was about 700 km, sun-synchronous
    radial_amplitude_m: float = 5.6
    cross_track_amplitude_m: float = 6.0
    tumble_rate_deg_s: float = 1.0  # target spin rate about a random body axis
    pointing_error_deg: float = 0.8  # 1-sigma camera pointing error per axis
    sample_spacing_s: float = 240.0  # time between images
    duration_orbits: float | None = None  # if set, spread the samples over this many orbits instead

    def __post_init__(self):
        for k, v in asdict(self).items():
            if v is not None and not (math.isfinite(v) and v >= 0):
                raise ValueError(f"HCWOrbit {k} must be finite and >= 0, got {v!r}")
        if self.radial_amplitude_m == 0 and self.cross_track_amplitude_m == 0:
            raise ValueError("HCWOrbit needs a non-zero radial or cross-track amplitude (the range would be 0)")

    @property
    def mean_motion(self) -> float:
        """Orbital rate of the target's circular orbit, rad/s."""
        a = 6378.137e3 + self.altitude_m
        return math.sqrt(MU_EARTH / a**3)


def hcw_positions(orbit: HCWOrbit, times: np.ndarray, phase: float = 0.0) -> np.ndarray:
    """Servicer positions (T, 3) in the target's LVLH frame at ``times`` (s), closed-form HCW."""
    u = orbit.mean_motion * np.asarray(times, dtype=np.float64) + phase
    a, b = orbit.radial_amplitude_m, orbit.cross_track_amplitude_m
    return np.stack([a * np.sin(u), 2 * a * np.cos(u), b * np.sin(u)], axis=-1)


def flight_like_poses(count: int = 25, seed: int = 0, orbit: HCWOrbit = HCWOrbit()) -> dict[str, np.ndarray]:
    """``count`` poses ``q`` (T, 4) wxyz, ``t`` (T, 3) m of the target seen by the servicer's camera, and times.

    ``x_C = R_BC x_B + t_BC`` as everywhere in jaxpose. Deterministic in ``seed``.
    """
    if not isinstance(count, int) or count < 1:
        raise ValueError(f"count must be a positive integer, got {count!r}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 25]))
    if orbit.duration_orbits is not None:
        period = 2 * math.pi / orbit.mean_motion
        times = np.linspace(0.0, orbit.duration_orbits * period, count, endpoint=False)
    else:
        times = np.arange(count) * orbit.sample_spacing_s
    phase = rng.uniform(0, 2 * math.pi)
    p_servicer = hcw_positions(orbit, times, phase)  # (T, 3) LVLH
    # Target attitude: body to LVLH, a random start spinning at a constant rate about a random body axis.
    start = Rotation.random(random_state=rng)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    spin = Rotation.from_rotvec(np.outer(np.deg2rad(orbit.tumble_rate_deg_s) * times, axis))
    r_lb = start * spin  # body -> LVLH at each time (spin in body axes)
    # Camera: boresight at the target plus a small pointing error, roll free (the servicer's attitude).
    boresight = -p_servicer / np.linalg.norm(p_servicer, axis=1, keepdims=True)
    err = Rotation.from_rotvec(rng.normal(scale=np.deg2rad(orbit.pointing_error_deg), size=(count, 3)))
    boresight = err.apply(boresight)
    roll = rng.uniform(0, 2 * math.pi, size=count)
    helper = np.where(np.abs(boresight[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    x0 = np.cross(helper, boresight)
    x0 /= np.linalg.norm(x0, axis=1, keepdims=True)
    y0 = np.cross(boresight, x0)
    x = np.cos(roll)[:, None] * x0 + np.sin(roll)[:, None] * y0
    y = np.cross(boresight, x)
    r_cl = np.stack([x, y, boresight], axis=1)  # rows: camera axes in LVLH, so this maps LVLH -> camera
    r_bc = r_cl @ r_lb.as_matrix()
    t_bc = np.einsum("tij,tj->ti", r_cl, -p_servicer)
    q = Rotation.from_matrix(r_bc).as_quat()[:, [3, 0, 1, 2]]
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return {"q": q, "t": t_bc, "time_s": times, "servicer_lvlh_m": p_servicer}
