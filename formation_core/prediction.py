"""What the other vehicles will do over the horizon (MODEL.md §5, §7): a live agent's plan
or its news extrapolated; a vehicle whose agent is gone, the failsafe it must be flying
(the setpoint-loss timeout, then its loiter, in the sense its vehicle chooses).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from formation_core.assignment import FormationPlaces
from formation_core.membership import Membership
from formation_core.plan import Plan
from formation_core.scenario import Scenario
from formation_core.vehicle import (
    VehicleParams,
    loiter_direction_clear_of,
    loiter_radius_m,
    loiter_track,
)

# a vehicle whose agent went silent holds its last command this long, then loiters: the
# vehicles' setpoint-loss timeout (FS_SP_TIMEOUT, 1 s by default, PX4's COM_OF_LOSS_T)
FAILSAFE_ASSUMED_S = 1.0


def straight(x0: Sequence[float], t0: float, times: NDArray[np.float64]
             ) -> NDArray[np.float64]:
    """State `x0` at `t0` extrapolated at constant speed and heading to `times`, (n, 4)."""
    return straight_many(np.array([x0], dtype=float), np.array([t0], dtype=float), times)[0]


def straight_many(x0: NDArray[np.float64], t0: NDArray[np.float64],
                  times: NDArray[np.float64]) -> NDArray[np.float64]:
    """`straight` of each row of `x0` (m, 4) from its `t0` (m,), (m, n, 4)."""
    dt = times[None, :] - t0[:, None]
    v, chi = x0[:, 2:3], x0[:, 3:4]
    return np.stack([x0[:, 0:1] + v * np.cos(chi) * dt, x0[:, 1:2] + v * np.sin(chi) * dt,
                     np.broadcast_to(v, dt.shape), np.broadcast_to(chi, dt.shape)], axis=2)


class NeighbourPrediction:
    """The predicted tracks of the other vehicles, from one agent's news of them."""

    def __init__(self, scenario: Scenario, vehicle: VehicleParams, membership: Membership,
                 places: FormationPlaces) -> None:
        self.scenario = scenario
        self.vehicle = vehicle
        self.membership = membership
        self.places = places
        # the failsafe sense predicted for a silent vehicle, per (uid, its entry state)
        self._sense_memo: dict[tuple[int, tuple[float, ...]], int] = {}
        self.zones_from(scenario)

    def zones_from(self, scenario: Scenario) -> None:
        """The geofence a silent vehicle's loiter keeps clear of (the scenario's zones)."""
        self._zones = np.array([[z.north_m, z.east_m, z.radius_m] for z in scenario.nfz])

    def track(self, uid: int, t_s: float, times: NDArray[np.float64],
              plans: Mapping[int, Plan]) -> NDArray[np.float64]:
        """(n, 4) predicted states of another vehicle at `times`, from the best news of it:

        While its agent is alive:
        1. its own fresh plan;
        2. else its broadcast, if that is the newest news, or its newest known state,
           extrapolated at constant speed and heading.
        Once its agent is gone (its plans say what a dead agent meant to do, not what its
        vehicle does):
        3. the loiter its broadcast says it flies;
        4. else the failsafe it must be flying - its last speed and heading for the
           setpoint-loss timeout, then the loiter about that point
           (`formation_core.vehicle.loiter_track`), predicted from the newest news on.
        """
        m = self.membership
        kn = m.known.get(uid)
        tr = m.traffic.get(uid)
        newest_is_broadcast = tr is not None and (kn is None or tr.t_s >= kn.t_s)
        news = m.newest(uid)
        assert news is not None  # a vehicle is tracked only once there is news of it
        if m.alive(uid):
            if self.fresh_plan(uid, plans):
                return plans[uid].shifted(t_s, len(times))
            return straight(news.state, news.t_s, times)
        if newest_is_broadcast and tr is not None and tr.loiter is not None:
            t0, x0, loiter = tr
            # the broadcast's radius is signed: negative is counter-clockwise
            return self._loiter_at(np.array(x0), t0, (loiter.north_m, loiter.east_m),
                                   abs(loiter.radius_m), x0[2], times,
                                   -1 if loiter.radius_m < 0 else 1)
        t0, x0 = news
        t_fs = t0 + FAILSAFE_ASSUMED_S
        entry = straight(x0, t0, np.array([t_fs]))[0]
        radius = loiter_radius_m(self.vehicle, float(x0[2]))
        center = (float(entry[0]), float(entry[1]))
        return self._loiter_at(entry, t_fs, center, radius, float(x0[2]), times,
                               self._loiter_direction(uid, entry, radius, float(x0[2])))

    def fresh_plan(self, uid: int, plans: Mapping[int, Plan]) -> bool:
        """`uid`'s plan heard this step is its newest news (case 1 of `track`)."""
        kn = self.membership.known.get(uid)
        return uid in plans and kn is not None and plans[uid].t0_s >= kn.t_s - 1e-9

    def tracks(self, uids: Sequence[int], t_s: float, times: NDArray[np.float64],
               plans: Mapping[int, Plan]) -> NDArray[np.float64]:
        """`track` of each of `uids`, (len(uids), n, 4). The straight extrapolations (case
        2: most of a large formation's far members) are computed together."""
        out = np.empty((len(uids), len(times), 4))
        rows: list[int] = []
        x0s: list[Sequence[float]] = []
        t0s: list[float] = []
        for k, uid in enumerate(uids):
            if self.membership.alive(uid) and not self.fresh_plan(uid, plans):
                news = self.membership.newest(uid)
                assert news is not None  # a vehicle is tracked only once there is news of it
                rows.append(k)
                x0s.append(news.state)
                t0s.append(news.t_s)
            else:
                out[k] = self.track(uid, t_s, times, plans)
        if rows:
            out[rows] = straight_many(np.array(x0s, dtype=float), np.array(t0s, dtype=float),
                                      times)
        return out

    def _loiter_direction(self, uid: int, entry: NDArray[np.float64], radius: float,
                          speed: float) -> int:
        """The sense `uid`'s vehicle chooses for its failsafe loiter, as the vehicle does
        (`vehicle.loiter_direction_clear_of`): its declared sense unless the other keeps it
        out of the no-fly zones longer."""
        key = (uid, tuple(float(x) for x in entry))
        if key not in self._sense_memo:
            placed = self.membership.placed.get(uid)
            sense = None if placed is None else self.places.failsafe_sense(
                placed.view, uid, placed.t0_s)
            if sense is not None:
                preferred = sense  # what its agent set last, as far as this one heard
            else:
                try:
                    preferred = self.scenario.vehicle(uid).loiter_direction
                except KeyError:
                    preferred = 1
            self._sense_memo[key] = loiter_direction_clear_of(
                entry, (float(entry[0]), float(entry[1])), radius, speed, self.vehicle,
                self._zones, preferred)
        return self._sense_memo[key]

    def _loiter_at(self, x0: NDArray[np.float64], t0: float, center: Sequence[float],
                   radius: float, speed: float, times: NDArray[np.float64], direction: int
                   ) -> NDArray[np.float64]:
        """The loiter from state `x0` at `t0`, sampled at `times` (on t0's control grid)."""
        dt = self.scenario.dt_s
        ahead = max(0, round((float(times[-1]) - t0) / dt))
        track = loiter_track(x0, (float(center[0]), float(center[1])), radius, speed,
                             self.vehicle, ahead, direction)
        full = np.vstack([np.asarray(x0, float)[None, :], track])
        idx = np.clip(np.round((times - t0) / dt).astype(int), 0, len(full) - 1)
        return full[idx]
