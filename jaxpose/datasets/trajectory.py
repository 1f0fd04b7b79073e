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

__all__ = ["HCWOrbit", "hcw_positions", "flight_like_poses", "flight_set_poses", "FLIGHT_SET"]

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


def hcw_positions(
    orbit: HCWOrbit, times: np.ndarray, phase: float = 0.0, along_offset: float = 0.0, cross_phase: float = 0.0
) -> np.ndarray:
    """Servicer positions (T, 3) in the target's LVLH frame at ``times`` (s), closed-form HCW.

    ``along_offset`` (m) shifts the ellipse along-track (still a bounded, drift-free solution) and
    ``cross_phase`` (rad) puts the cross-track oscillation out of phase with the in-plane one."""
    u = orbit.mean_motion * np.asarray(times, dtype=np.float64) + phase
    a, b = orbit.radial_amplitude_m, orbit.cross_track_amplitude_m
    return np.stack([a * np.sin(u), along_offset + 2 * a * np.cos(u), b * np.sin(u + cross_phase)], axis=-1)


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
    err = Rotation.from_rotvec(rng.normal(scale=np.deg2rad(orbit.pointing_error_deg), size=(count, 3)))
    q, t_bc = _camera_poses(p_servicer, r_lb, err, rng.uniform(0, 2 * math.pi, size=count))
    return {"q": q, "t": t_bc, "time_s": times, "servicer_lvlh_m": p_servicer}


def _camera_poses(p_servicer, r_lb, pointing_error, roll):
    """Body-to-camera poses of a camera at ``p_servicer`` (T, 3) LVLH looking at the target (body to LVLH
    ``r_lb``), its boresight turned by ``pointing_error`` (Rotation, T) and rolled by ``roll`` (T,) radians."""
    boresight = -p_servicer / np.linalg.norm(p_servicer, axis=1, keepdims=True)
    boresight = pointing_error.apply(boresight)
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
    return q, t_bc


#: The ``flight-1k`` set: how many relative orbits, images per orbit, the range band (m), the largest pointing
#: error (deg; 6.4 deg puts the target a fifth of a 227-pixel, 31.5 deg image off centre) and tumble rates (deg/s).
FLIGHT_SET = {
    "trajectories": 50,
    "range_m": (6.0, 14.0),
    "max_pointing_deg": 6.4,
    "tumble_deg_s": (0.5, 3.0),
}


def flight_set_poses(
    count: int = 1000,
    seed: int = 0,
    trajectories: int = FLIGHT_SET["trajectories"],
    *,
    max_pointing_deg: float = FLIGHT_SET["max_pointing_deg"],
    stream: int = 0,
) -> dict:
    """``count`` poses from ``trajectories`` simulated rendezvous, none on a label grid (the ``flight-1k`` set).

    Each relative orbit draws its own HCW ellipse (radial amplitude 2-6 m, cross-track 0-7 m, along-track offset
    within 7 m, its own phases), its own tumbling target (a random attitude spinning at 0.5-3 deg/s about a random
    body axis) and its images at random times over one orbit whose range falls in 6-14 m. The camera's roll is
    free and its pointing error is uniform in direction and in angle up to ``max_pointing_deg`` (6.4; 0 puts the
    target's origin on the boresight). Deterministic in ``seed`` and ``stream``: stream 0 is the ``flight-1k``
    test set's, and another stream draws other orbits from the same seed (the ``flight-train`` set's is 1).
    Returns ``q`` (N, 4), ``t`` (N, 3), ``time_s`` and ``trajectory`` (N,) the orbit each image comes from."""
    if not isinstance(count, int) or count < 1:
        raise ValueError(f"count must be a positive integer, got {count!r}")
    if not isinstance(trajectories, int) or not (1 <= trajectories <= count):
        raise ValueError(f"trajectories must be an integer in 1..count, got {trajectories!r}")
    if not (math.isfinite(max_pointing_deg) and 0 <= max_pointing_deg <= 90):
        raise ValueError(f"max_pointing_deg must be in 0..90 deg, got {max_pointing_deg!r}")
    if not isinstance(stream, int) or stream < 0:
        raise ValueError(f"stream must be a non-negative integer, got {stream!r}")
    key = [int(seed), 1000] + ([stream] if stream else [])  # stream 0: the flight-1k set's draws, unchanged
    rng = np.random.default_rng(np.random.SeedSequence(key))
    lo, hi = FLIGHT_SET["range_m"]
    per = np.full(trajectories, count // trajectories)
    per[: count % trajectories] += 1
    qs, ts, times, which = [], [], [], []
    for k, n_k in enumerate(per):
        while True:  # draw an orbit until it spends enough time inside the range band
            orbit = HCWOrbit(
                radial_amplitude_m=rng.uniform(2.0, 6.0),
                cross_track_amplitude_m=rng.uniform(0.0, 7.0),
                tumble_rate_deg_s=rng.uniform(*FLIGHT_SET["tumble_deg_s"]),
            )
            period = 2 * math.pi / orbit.mean_motion
            offset, phase, cross = rng.uniform(-7.0, 7.0), rng.uniform(0, 2 * math.pi), rng.uniform(0, 2 * math.pi)
            grid = np.linspace(0.0, period, 720, endpoint=False)
            rng_m = np.linalg.norm(hcw_positions(orbit, grid, phase, offset, cross), axis=1)
            if np.mean((rng_m >= lo) & (rng_m <= hi)) >= 0.2:
                break
        t_k = np.empty(0)
        while len(t_k) < n_k:
            cand = np.sort(rng.uniform(0.0, period, size=4 * n_k))
            r_c = np.linalg.norm(hcw_positions(orbit, cand, phase, offset, cross), axis=1)
            t_k = np.sort(np.concatenate([t_k, cand[(r_c >= lo) & (r_c <= hi)]]))
        t_k = t_k[np.linspace(0, len(t_k) - 1, n_k).round().astype(int)]
        p = hcw_positions(orbit, t_k, phase, offset, cross)
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        spin = Rotation.from_rotvec(np.outer(np.deg2rad(orbit.tumble_rate_deg_s) * t_k, axis))
        r_lb = Rotation.random(random_state=rng) * spin
        direction = rng.normal(size=(n_k, 3))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        # a pointing error perpendicular to the line of sight, uniform in angle up to the largest
        los = -p / np.linalg.norm(p, axis=1, keepdims=True)
        direction -= np.einsum("ti,ti->t", direction, los)[:, None] * los
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        angle = np.deg2rad(max_pointing_deg) * rng.uniform(0.0, 1.0, size=n_k)
        q, t = _camera_poses(
            p, r_lb, Rotation.from_rotvec(direction * angle[:, None]), rng.uniform(0, 2 * math.pi, n_k)
        )
        qs.append(q)
        ts.append(t)
        times.append(t_k)
        which.append(np.full(n_k, k))
    return {
        "q": np.concatenate(qs),
        "t": np.concatenate(ts),
        "time_s": np.concatenate(times),
        "trajectory": np.concatenate(which),
    }
