"""Threat models (paper (7)-(12), MODEL.md §4): radars with cooperative jamming, no-fly zones.

Each formula is one function taking distances (metres) and cosines, written so that it runs
as plain numpy on arrays and compiled by numba on scalars (``register_jitable``): the DMPC
kernel, the numpy baseline and the report's detection count share them.
"""

from __future__ import annotations

import math

import numpy as np

from formation_core.jitable import register_jitable
from formation_core.vehicle import P_CHIHI, P_CHILO, P_VMIN, discrete_step

# steps of the way out simulated before its straight line (`nfz_escape_violation`): a 30 deg
# turn at the rate limit, then the heading lag's tail
ESCAPE_STEPS = 10


@register_jitable
def ewr_effective_radius(r_max_m, r_jam_m, jammer_to_radar_m):  # type: ignore[no-untyped-def]
    """(7) as resolved: R_eff = min(R_max, max(0, |p - p_J| - R_jam))."""
    return np.minimum(r_max_m, np.maximum(0.0, jammer_to_radar_m - r_jam_m))


@register_jitable
def ewr_violation(uav_to_radar_m, r_eff_m, margin_m):  # type: ignore[no-untyped-def]
    """(10) read with 3.2.1's text: a UAV must stay beyond R_eff (+ planning margin).

    Returns metres inside the (tightened) detection disc, 0 when safe.
    """
    return np.maximum(0.0, r_eff_m + margin_m - uav_to_radar_m)


@register_jitable
def adr_violation(  # type: ignore[no-untyped-def]
    rho_i_m, rho_j_m, cos_angle, r_max_m, r_adr_m, half_beam_rad, margin_m, jammed
):
    """(8)/(11): an air-defence radar sees UAV i unless it is outside R_max, or (with a jammer
    J assigned) it hides in J's strobe: rho_i - rho_J - R_adr > 0 and the angle between
    (p_i - p) and (p_J - p) is within beta/2.

    Returns metres of violation: the smaller of "distance to get outside R_max" and (when
    jammed) "distance to get into the strobe" (range deficit plus the lateral deficit
    rho_i * (angle - beta/2)); 0 when safe.
    """
    outside = np.maximum(0.0, r_max_m + margin_m - rho_i_m)
    if not jammed:
        return outside
    angle = np.arccos(np.minimum(1.0, np.maximum(-1.0, cos_angle)))
    lateral = np.maximum(0.0, angle - half_beam_rad + margin_m / np.maximum(rho_i_m, 1.0))
    # (8) is strict (rho_i - rho_J - R_adr > 0): exactly on the boundary counts as seen
    behind = rho_j_m + r_adr_m + margin_m - rho_i_m
    strobe = np.maximum(behind, 0.0) + (behind >= 0.0) * 1e-9 + rho_i_m * lateral
    return np.minimum(outside, strobe)


@register_jitable
def nfz_violation(uav_to_center_m, radius_m, margin_m):  # type: ignore[no-untyped-def]
    """(9)/(12): outside the zone's circle (+ margin). Metres inside, 0 when clear."""
    return np.maximum(0.0, radius_m + margin_m - uav_to_center_m)


def cos_between(ax: float, ay: float, bx: float, by: float) -> float:
    """Cosine of the angle between two plane vectors (1 for a zero vector)."""
    na, nb = math.hypot(ax, ay), math.hypot(bx, by)
    if na == 0.0 or nb == 0.0:
        return 1.0
    return (ax * bx + ay * by) / (na * nb)


@register_jitable
def _escape_path_violation(n, e, v, chi, heading, zn, ze, radius_m, margin_m, p):  # type: ignore[no-untyped-def]
    """Metres inside one zone (+ margin) at the worst point of one way out: ESCAPE_STEPS
    steps commanded to `heading` at v_min (the tightest turn), then the straight line on."""
    worst = nfz_violation(np.sqrt((n - zn) ** 2 + (e - ze) ** 2), radius_m, margin_m)
    for _ in range(ESCAPE_STEPS):
        n, e, v, chi = discrete_step(n, e, v, chi, p[P_VMIN], heading, p)
        worst = np.maximum(worst, nfz_violation(np.sqrt((n - zn) ** 2 + (e - ze) ** 2),
                                                radius_m, margin_m))
    wn, we = zn - n, ze - e
    along = np.maximum(0.0, wn * np.cos(chi) + we * np.sin(chi))
    gap = np.sqrt((wn - along * np.cos(chi)) ** 2 + (we - along * np.sin(chi)) ** 2)
    return np.maximum(worst, nfz_violation(gap, radius_m, margin_m))


@register_jitable
def nfz_escape_violation(n, e, v, chi, nfz, margin_m, p):  # type: ignore[no-untyped-def]
    """A longer look at the no-fly zones than the horizon's (MODEL-CHOICES "S4 under
    jamming"): from a plan's last state, the best of three ways out - turn to either heading
    bound, or hold the heading - each flown on for good, must clear every zone (+ margin).
    Metres inside, summed over the zones, for the best way; 0 when one clears them all and
    always 0 without heading bounds (a vehicle that may turn round never is cornered).

    Under the paper's 80-110 deg bounds a UAV on a zone's near side cannot turn away from
    it: a plan may be clear for its 8 steps and still leave no way out (paper run with
    stations, the lead's agent lost at 80 s: UAV 3 went round its loiter on the zone side
    and 62 steps into zone 2)."""
    if math.isnan(p[P_CHILO]):
        return 0.0 * n
    best = 0.0 * n + np.inf
    for way in range(3):
        total = 0.0 * n
        for z in range(nfz.shape[0]):
            heading = p[P_CHILO] if way == 0 else (p[P_CHIHI] if way == 1 else chi)
            total = total + _escape_path_violation(n, e, v, chi, heading, nfz[z, 0],
                                                   nfz[z, 1], nfz[z, 2], margin_m, p)
        best = np.minimum(best, total)
    return best
