"""MAVLink routing between the vehicle's links (mavlink.io "Routing"), pure.

The router learns on which link each (sysid, compid) was heard and decides, for each incoming
message, whether the vehicle itself handles it and to which other links its bytes go
(unchanged, signature included). A message never goes back out of the link it came in on.

- no target, or target system 0 (broadcast): handled locally and forwarded to every other link;
- target = this system, component 0: handled locally, and forwarded to the other links where
  components of this system were heard, or to the companion link by default;
- target = this system, component = this vehicle (1): handled locally only;
- target = this system, another component (e.g. the agent, 191): forwarded to the link where
  it was heard, else to the companion (API) link, where the onboard agent lives;
- target = another system: forwarded to the links where that system was heard; unheard, it is
  forwarded upstream (to every other link) only when it came from the companion link (the
  agent answering a ground station that the vehicle has not heard yet), else dropped and
  counted as a wrong target.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

__all__ = ["Route", "Router"]

MAX_ROUTES = 256


@dataclass(frozen=True)
class Route:
    local: bool
    forward: tuple[int, ...] = ()
    wrong_target: bool = False


class Router:
    def __init__(self, sysid: int, compid: int, n_links: int, companion_link: int | None,
                 ) -> None:
        self.sysid = sysid
        self.compid = compid
        self.n_links = n_links
        self.companion_link = companion_link
        self._seen: OrderedDict[tuple[int, int], int] = OrderedDict()

    def learn(self, link: int, sysid: int, compid: int) -> None:
        """Remember that (sysid, compid) talks on `link` (most recent link wins)."""
        key = (sysid, compid)
        if key == (self.sysid, self.compid):
            return
        if key in self._seen:
            self._seen.move_to_end(key)
        elif len(self._seen) >= MAX_ROUTES:
            self._seen.popitem(last=False)
        self._seen[key] = link

    def link_of(self, sysid: int, compid: int) -> int | None:
        return self._seen.get((sysid, compid))

    def _links_of_system(self, sysid: int, exclude: int) -> set[int]:
        return {lk for (s, c), lk in self._seen.items()
                if s == sysid and lk != exclude and (s, c) != (self.sysid, self.compid)}

    def route(self, link: int, target: tuple[int, int] | None) -> Route:
        others = tuple(lk for lk in range(self.n_links) if lk != link)
        if target is None or target[0] == 0:
            return Route(local=True, forward=others)
        ts, tc = target
        comp = self.companion_link
        if ts == self.sysid:
            if tc == self.compid:
                return Route(local=True)
            if tc == 0:
                fwd = self._links_of_system(ts, exclude=link)
                if not fwd and comp is not None and comp != link:
                    fwd = {comp}
                return Route(local=True, forward=tuple(sorted(fwd)))
            lk = self._seen.get((ts, tc))
            if lk is None:
                lk = comp
            if lk is None or lk == link:
                return Route(local=False, wrong_target=True)
            return Route(local=False, forward=(lk,))
        lk = self._seen.get((ts, tc)) if tc != 0 else None
        fwd = {lk} if lk is not None and lk != link else self._links_of_system(ts, exclude=link)
        if not fwd and link == comp:
            fwd = set(others)
        if not fwd:
            return Route(local=False, wrong_target=True)
        return Route(local=False, forward=tuple(sorted(fwd)))
