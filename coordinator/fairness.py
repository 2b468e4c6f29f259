"""Weighted fair sharing of the farm among clients (pure).

Start-time fair queuing over rollout jobs. Each client has a *virtual time*:
the cost of the jobs it was given (in body-seconds, coordinator/admission.py)
divided by its weight. The next free credit goes to the client with work
waiting whose virtual time is lowest; a client coming back from idle is lifted
to the virtual time of the last client served, so idling earns no credit to
spend in a burst later. Backlogged clients with equal weights therefore get
equal shares of simulation whatever number of queries each sends, and a client
with weight 2 gets twice the share of one with weight 1.

Clients are identified by the shell (coordinator/service.py): by the credential
the router's access control binds to the key, or by the id a client declares.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Mapping


@dataclass
class ClientShare:
    client: str
    weight: float
    vtime: float = 0.0
    queries: int = 0
    body_seconds: float = 0.0
    rollouts: int = 0


class FairShare:
    def __init__(self, weights: Mapping[str, float] | None = None, default_weight: float = 1.0):
        self.weights = dict(weights or {})
        self.default_weight = default_weight
        self.clients: dict[str, ClientShare] = {}
        self._floor = 0.0  # virtual time of the client served last

    def weight(self, client: str) -> float:
        return max(1e-6, float(self.weights.get(client, self.default_weight)))

    def join(self, client: str) -> ClientShare:
        """A query of ``client`` was admitted."""
        share = self.clients.get(client)
        if share is None:
            share = self.clients[client] = ClientShare(client, self.weight(client), vtime=self._floor)
        share.queries += 1
        return share

    def leave(self, client: str) -> None:
        """A query of ``client`` ended; a client with none left is forgotten."""
        share = self.clients.get(client)
        if share is None:
            return
        share.queries -= 1
        if share.queries <= 0:
            del self.clients[client]

    def order(self, candidates: Iterable[str]) -> list[str]:
        """Clients with work waiting, in the order they should be served (lowest virtual time first)."""
        shares = [self.clients[c] for c in candidates if c in self.clients]
        for share in shares:
            if share.vtime < self._floor:
                share.vtime = self._floor
        return [s.client for s in sorted(shares, key=lambda s: (s.vtime, s.client))]

    def charge(self, client: str, body_seconds: float, rollouts: int) -> None:
        """``client`` was given a job of this cost."""
        share = self.clients.get(client)
        if share is None:
            return
        self._floor = max(self._floor, share.vtime)
        share.vtime += body_seconds / share.weight
        share.body_seconds += body_seconds
        share.rollouts += rollouts
