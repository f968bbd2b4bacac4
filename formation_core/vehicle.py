"""Vehicle model (paper (1)-(3), MODEL.md §2): discrete predictor and continuous plant.

State x = [north_m, east_m, speed_mps, heading_rad]; command u = [speed_cmd_mps, heading_cmd_rad].
Arrays carry the state on their last axis; :data:`NORTH`, :data:`EAST`, :data:`SPEED`,
:data:`HEADING` name the columns.

`discrete_step` is written once and runs two ways (numba's `register_jitable`): compiled on
scalars inside the fused DMPC kernel, and as plain numpy on arrays (over particles,
vehicles) everywhere else.
`plant_step` is the same model in continuous time, the one plant that `sim` and
`vehicle_sim` fly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from formation_core.jitable import register_jitable
from formation_core.scenario import Limits

NORTH, EAST, SPEED, HEADING = 0, 1, 2, 3
TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class VehicleParams:
    """Limits in SI units and radians, and the lags, for one control step `dt_s`."""

    dt_s: float
    v_min_mps: float
    v_max_mps: float
    dv_max_mps2: float
    dheading_max_rps: float
    alpha_v: float  # lag constant in steps: time constant alpha_v * dt_s
    alpha_heading: float
    heading_min_rad: float = math.nan  # absolute course bounds; NaN = none
    heading_max_rad: float = math.nan

    @classmethod
    def from_limits(cls, limits: Limits, dt_s: float) -> VehicleParams:
        h_min, h_max = limits.heading_min_deg, limits.heading_max_deg
        lo = math.radians(h_min) if h_min is not None else math.nan
        hi = math.radians(h_max) if h_max is not None else math.nan
        return cls(
            dt_s=dt_s,
            v_min_mps=limits.v_min_mps,
            v_max_mps=limits.v_max_mps,
            dv_max_mps2=limits.dv_max_mps2,
            dheading_max_rps=math.radians(limits.dheading_max_dps),
            alpha_v=limits.alpha_v,
            alpha_heading=limits.alpha_heading,
            heading_min_rad=lo,
            heading_max_rad=hi,
        )

    def as_array(self) -> NDArray[np.float64]:
        """Packed for compiled kernels, in the order of :func:`discrete_step`'s `p`."""
        return np.array([
            self.dt_s, self.v_min_mps, self.v_max_mps, self.dv_max_mps2 * self.dt_s,
            self.dheading_max_rps * self.dt_s, self.alpha_v, self.alpha_heading,
            self.heading_min_rad, self.heading_max_rad,
        ])

    def with_changes(self, **kw: float) -> VehicleParams:
        from dataclasses import replace

        return replace(self, **kw)


# indices into VehicleParams.as_array()
P_DT, P_VMIN, P_VMAX, P_DV, P_DCHI, P_AV, P_ACHI, P_CHILO, P_CHIHI = range(9)


@register_jitable
def wrap(a):  # type: ignore[no-untyped-def]
    """Wrap an angle (scalar or array) to (-pi, pi]; numba-compatible.

    pi - mod(pi - a, 2 pi), with the mod written via floor (several times faster compiled).
    """
    b = math.pi - a
    return math.pi - (b - TWO_PI * np.floor(b / TWO_PI))


def wrap_float(a: float) -> float:
    """`wrap` for one Python float, bit for bit, without numpy's per-call cost (for scalar
    loops run from Python, such as the detour guidance)."""
    b = math.pi - a
    return math.pi - (b - TWO_PI * math.floor(b / TWO_PI))


@register_jitable
def clamp_heading(chi, lo, hi):  # type: ignore[no-untyped-def]
    """Keep chi inside absolute bounds [lo, hi] (radians, hi - lo < 2 pi); NaN bounds = none.

    The offset from the centre of the bounds is wrapped first, so bounds that straddle
    north work as well as the paper's 80..110 deg.
    """
    if math.isnan(lo):
        return chi
    mid = 0.5 * (lo + hi)
    half = 0.5 * (hi - lo)
    off = wrap(chi - mid)
    return chi + (np.minimum(np.maximum(off, -half), half) - off)


def clamp_heading_float(chi: float, lo: float, hi: float) -> float:
    """`clamp_heading` for Python floats, bit for bit (see `wrap_float`)."""
    if math.isnan(lo):
        return chi
    mid = 0.5 * (lo + hi)
    half = 0.5 * (hi - lo)
    off = wrap_float(chi - mid)
    return chi + (min(max(off, -half), half) - off)


@register_jitable
def discrete_step(north, east, v, chi, v_cmd, chi_cmd, p):  # type: ignore[no-untyped-def]
    """One step of the prediction model (1) with the saturations of (3), MODEL.md §2.

        north(k+1) = north + v cos(chi) tau
        east(k+1)  = east  + v sin(chi) tau
        v(k+1)     = v   + sat_dv((v_c - v) / alpha_v)
        chi(k+1)   = chi + sat_dchi(wrap(chi_c - chi) / alpha_chi)

    Works on float scalars (compiled) and on numpy arrays of any matching shape. The heading
    is kept continuous (not re-wrapped) so that a turn through north stays smooth.
    """
    tau = p[P_DT]
    north_next = north + v * np.cos(chi) * tau
    east_next = east + v * np.sin(chi) * tau
    dv = np.minimum(np.maximum((v_cmd - v) / p[P_AV], -p[P_DV]), p[P_DV])
    v_next = np.minimum(np.maximum(v + dv, p[P_VMIN]), p[P_VMAX])
    dchi = np.minimum(np.maximum(wrap(chi_cmd - chi) / p[P_ACHI], -p[P_DCHI]), p[P_DCHI])
    chi_next = clamp_heading(chi + dchi, p[P_CHILO], p[P_CHIHI])
    return north_next, east_next, v_next, chi_next


def predict(
    x0: NDArray[np.float64], v_cmd: NDArray[np.float64], chi_cmd: NDArray[np.float64],
    params: VehicleParams,
) -> NDArray[np.float64]:
    """Roll the discrete model over a horizon.

    `x0` is (..., 4); `v_cmd`, `chi_cmd` are (..., N) command sequences. Returns the predicted
    states at k+1..k+N as (..., N, 4). Vectorised over the leading axes (particles).
    """
    p = params.as_array()
    x0 = np.asarray(x0, float)
    n_steps = v_cmd.shape[-1]
    shape = np.broadcast_shapes(x0.shape[:-1], v_cmd.shape[:-1])
    out = np.empty((*shape, n_steps, 4))
    north, east, v, chi = (np.broadcast_to(x0[..., k], shape) for k in range(4))
    for s in range(n_steps):  # the recursion is sequential in s; vectorised over particles
        north, east, v, chi = discrete_step(north, east, v, chi, v_cmd[..., s], chi_cmd[..., s], p)
        out[..., s, NORTH], out[..., s, EAST] = north, east
        out[..., s, SPEED], out[..., s, HEADING] = v, chi
    return out


def plant_derivative_limits(params: VehicleParams) -> tuple[float, float, float, float]:
    """(time constant v s, time constant chi s, max dv/dt, max dchi/dt) of the plant."""
    return (
        params.alpha_v * params.dt_s,
        params.alpha_heading * params.dt_s,
        params.dv_max_mps2,
        params.dheading_max_rps,
    )


def plant_step(
    state: NDArray[np.float64], cmd: NDArray[np.float64], params: VehicleParams, h_s: float,
) -> NDArray[np.float64]:
    """Advance the continuous plant by `h_s` seconds (MODEL.md §2), vectorised over vehicles.

        d north/dt = v cos chi                      (m/s)
        d east/dt  = v sin chi                      (m/s)
        dv/dt      = sat(dv_max, (v_c - v) / T_v)           T_v   = alpha_v   * tau
        dchi/dt    = sat(dchi_max, wrap(chi_c - chi) / T_chi) T_chi = alpha_chi * tau

    First-order lags with the model's rate and range limits. Integrated with Heun's method
    on position (speed and heading are advanced first-order exactly at the saturated rate
    over the small step), which is accurate to well under a metre at h_s = 0.05 s.
    """
    x = np.asarray(state, float)
    u = np.asarray(cmd, float)
    t_v, t_chi, dv_max, dchi_max = plant_derivative_limits(params)
    if x.ndim == 1 and u.ndim == 1:
        return _plant_step_one(x, u, params, h_s, t_v, t_chi, dv_max, dchi_max)
    v, chi = x[..., SPEED], x[..., HEADING]
    v_c = np.clip(u[..., 0], params.v_min_mps, params.v_max_mps)
    # exact first-order lag over h, then rate-limited
    dv = (v_c - v) * (1.0 - math.exp(-h_s / t_v))
    dv = np.clip(dv, -dv_max * h_s, dv_max * h_s)
    err = wrap(u[..., 1] - chi)
    dchi = err * (1.0 - math.exp(-h_s / t_chi))
    dchi = np.clip(dchi, -dchi_max * h_s, dchi_max * h_s)
    v_next = np.clip(v + dv, params.v_min_mps, params.v_max_mps)
    chi_next = clamp_heading(chi + dchi, params.heading_min_rad, params.heading_max_rad)
    out = np.empty(np.broadcast_shapes(x.shape, (*u.shape[:-1], 4)))
    out[..., NORTH] = x[..., NORTH] + 0.5 * h_s * (v * np.cos(chi) + v_next * np.cos(chi_next))
    out[..., EAST] = x[..., EAST] + 0.5 * h_s * (v * np.sin(chi) + v_next * np.sin(chi_next))
    out[..., SPEED] = v_next
    out[..., HEADING] = chi_next
    return out


def _plant_step_one(x: NDArray[np.float64], u: NDArray[np.float64], params: VehicleParams,
                    h_s: float, t_v: float, t_chi: float, dv_max: float,
                    dchi_max: float) -> NDArray[np.float64]:
    """`plant_step` for one vehicle in Python floats: the same operations in the same order,
    bit for bit (min/max for clip; numpy's cos and sin, as the array path has them), without
    numpy's per-call cost on 4-element arrays (a vehicle takes 20 of these a second)."""
    v, chi = float(x[SPEED]), float(x[HEADING])
    v_c = min(max(float(u[0]), params.v_min_mps), params.v_max_mps)
    dv = (v_c - v) * (1.0 - math.exp(-h_s / t_v))
    dv = min(max(dv, -dv_max * h_s), dv_max * h_s)
    err = wrap_float(float(u[1]) - chi)
    dchi = err * (1.0 - math.exp(-h_s / t_chi))
    dchi = min(max(dchi, -dchi_max * h_s), dchi_max * h_s)
    v_next = min(max(v + dv, params.v_min_mps), params.v_max_mps)
    chi_next = clamp_heading_float(chi + dchi, params.heading_min_rad, params.heading_max_rad)
    cos0, sin0 = float(np.cos(chi)), float(np.sin(chi))
    cos1, sin1 = float(np.cos(chi_next)), float(np.sin(chi_next))
    return np.array((float(x[NORTH]) + 0.5 * h_s * (v * cos0 + v_next * cos1),
                     float(x[EAST]) + 0.5 * h_s * (v * sin0 + v_next * sin1), v_next, chi_next))


def plant_advance(
    state: NDArray[np.float64], cmd: NDArray[np.float64], params: VehicleParams,
    duration_s: float, h_s: float,
) -> NDArray[np.float64]:
    """Integrate the plant over `duration_s` in steps of at most `h_s` (command held)."""
    n = max(1, math.ceil(duration_s / h_s - 1e-9))
    h = duration_s / n
    x = np.asarray(state, float)
    for _ in range(n):
        x = plant_step(x, cmd, params, h)
    return x


def turn_rate_rps(chi_prev: float, chi_next: float, h_s: float) -> float:
    """Heading rate over a step, wrapped (for roll = atan(v * rate / g))."""
    return float(wrap(chi_next - chi_prev)) / h_s


# --------------------------------------------------------------------------- failsafe loiter

LOITER_GAIN = 1.0  # the vector field's convergence: atan(gain * radial error / radius)
LOITER_TURN_MARGIN = 1.5  # loiter radius = 1.5 x the tightest turn at the held speed


def loiter_radius_m(params: VehicleParams, speed_mps: float, min_radius_m: float = 0.0) -> float:
    """The failsafe loiter's radius (m): 1.5 times the tightest turn the vehicle can fly at
    `speed_mps` (v / dchi_max), or `min_radius_m` if larger (the FS_LOIT_RAD parameter)."""
    _, _, _, dchi_max = plant_derivative_limits(params)
    return max(float(min_radius_m), LOITER_TURN_MARGIN * float(speed_mps) / dchi_max)


def loiter_lead_rad(params: VehicleParams, speed_mps: float, radius_m: float) -> float:
    """The heading lead (rad) that makes a first-order heading lag turn at the circle's own
    rate v / R: the error that drives dchi/dt = err / T_chi, i.e. (v / R) T_chi."""
    t_chi = params.alpha_heading * params.dt_s
    return float(speed_mps) / float(radius_m) * t_chi


def loiter_heading(north_m: float, east_m: float, center_north_m: float, center_east_m: float,
                   radius_m: float, heading_rad: float, lead_rad: float = 0.0,
                   direction: int = 1) -> float:
    """Heading command (rad) of a loiter about the centre (a vector field), clockwise seen
    from above for `direction` +1, counter-clockwise for -1 (the mirror image):

        theta = bearing from the centre to the vehicle (its own heading at the centre)
        outside (d >= R): chi_c = theta + dir (pi/2 + atan(k (d - R) / R) + lead)
        inside  (d <  R): chi_c = theta + dir (pi/2 + lead) (d / R)^2

    On the circle it is the tangent (clockwise seen from above, north up) plus the lead the
    heading lag needs to turn at v / R (`loiter_lead_rad`); outside it turns in. Inside it
    flies out along its course (at the centre: straight on) and bends onto the circle as it
    nears it, so a vehicle entering the failsafe where it stands does not turn at once into
    its neighbours: it holds its course for the first seconds (about 0.4 R before it has
    turned 15 deg), which is the time they get to open the gap. Every start converges.
    """
    dn, de = north_m - center_north_m, east_m - center_east_m
    d = math.hypot(dn, de)
    theta = math.atan2(de, dn) if d > 1e-6 else heading_rad
    if d < radius_m:
        return wrap_float(theta + direction * (0.5 * math.pi + lead_rad) * (d / radius_m) ** 2)
    return wrap_float(theta + direction * (
        0.5 * math.pi + math.atan(LOITER_GAIN * (d - radius_m) / radius_m) + lead_rad))


def loiter_params(params: VehicleParams) -> VehicleParams:
    """The vehicle as it flies its failsafe loiter: the scenario's absolute heading bounds
    (a course corridor of the mission, e.g. the paper's 80-110 deg) no longer apply, or it
    could not turn around; its speed, rate and lag limits do."""
    return params.with_changes(heading_min_rad=math.nan, heading_max_rad=math.nan)


def loiter_track(state: NDArray[np.float64], center_ne: tuple[float, float], radius_m: float,
                 speed_mps: float, params: VehicleParams, n_steps: int,
                 direction: int = 1) -> NDArray[np.float64]:
    """The predictor (`discrete_step`, one control step each) flying the loiter from `state`
    (`direction` as `loiter_heading`): (n_steps, 4) states at dt, 2 dt, ... - how an agent
    predicts a vehicle in failsafe."""
    p = loiter_params(params).as_array()
    lead = loiter_lead_rad(params, speed_mps, radius_m)
    n, e, v, chi = (float(x) for x in state)
    out = np.empty((n_steps, 4))
    for s in range(n_steps):
        chi_c = loiter_heading(n, e, center_ne[0], center_ne[1], radius_m, chi, lead, direction)
        n, e, v, chi = (float(x) for x in discrete_step(n, e, v, chi, speed_mps, chi_c, p))
        out[s] = (n, e, v, chi)
    return out


def loiter_direction_clear_of(state: NDArray[np.float64], center_ne: tuple[float, float],
                              radius_m: float, speed_mps: float, params: VehicleParams,
                              zones: NDArray[np.float64], preferred: int = 1) -> int:
    """The loiter's sense (+1 clockwise, -1 counter-clockwise) that keeps the vehicle out of
    the no-fly zones longest over its first lap and a quarter (`zones`: (Z, 3) north, east,
    radius of their enclosing circles); `preferred` when both do equally well. The vehicle
    holds its geofence as PX4's does, and the others, knowing the same zones, predict it."""
    zones = np.asarray(zones, dtype=float).reshape(-1, 3)
    if not len(zones):
        return -1 if preferred < 0 else 1
    dt = params.dt_s
    n_steps = max(1, math.ceil(1.25 * 2.0 * math.pi * radius_m / max(speed_mps, 1e-6) / dt))

    def first_entry(direction: int) -> int:
        track = loiter_track(state, center_ne, radius_m, speed_mps, params, n_steps, direction)
        inside = (np.hypot(track[:, None, 0] - zones[None, :, 0],
                           track[:, None, 1] - zones[None, :, 1]) < zones[None, :, 2]).any(axis=1)
        return int(np.argmax(inside)) if inside.any() else n_steps + 1

    first = -1 if preferred < 0 else 1
    return first if first_entry(first) >= first_entry(-first) else -first
