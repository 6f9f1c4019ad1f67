"""The radio at the receiver: a follower's neighbours' data as it arrives, and the world's link
decisions of the tick applied to it (docs/architecture.md, docs/faults.md). No I/O.

Follower i hears each graph neighbour j on j's own key; what arrives is kept by the tick it is
for. The world's inbox of tick k says, per neighbour, whether the link lets j's data through (code
0), over a link delayed by n ticks the data of tick k - n, else why not (range, injected, lost,
delay: ``contract/radio.py``). :meth:`Radio.deliver` hands the law exactly the data that crossed
a live link, sorted by id, and counts by cause the links whose data does not reach it; with
network links, data that had not arrived in time counts as the link down, cause ``network``.
"""

from __future__ import annotations

import collections
from collections.abc import Iterable, Sequence

from formation.contract.messages.lockstep import Inbox, NbrData, heard_inbox
from formation.contract.radio import CAUSE_NETWORK, CAUSES, LOST, UP


class Radio:
    """Follower ``fid``'s side of its links to its graph neighbours ``neighbours`` (sorted)."""

    def __init__(self, fid: int, neighbours: Sequence[int], max_delay: int) -> None:
        self.fid = fid
        self.neighbours = tuple(sorted(neighbours))
        self.max_delay = max_delay
        self.data: dict[int, dict[int, NbrData]] = {j: {} for j in self.neighbours}
        # per cause: the link-ticks whose neighbour data did not reach the law
        self.unheard: collections.Counter[str] = collections.Counter()
        self.network_from: collections.Counter[int] = collections.Counter()  # j -> ticks (network)
        self.given_up: set[tuple[int, int]] = (
            set()
        )  # (j, tick): data the law went without (network)
        # (j, tick): links that were not up at a tick this follower computed (their data, which
        # may arrive after the tick, crossed no live link)
        self.down: set[tuple[int, int]] = set()
        self.first: int | None = None  # the first tick this follower computed

    def too_old(self, j: int, k: int) -> str | None:
        """Why j's datum of tick ``k``, older than the receiver's window, is dropped: ``late``
        (the law went without it: network links), ``stale``; or None: it is let go uncounted,
        since its link was down at that tick, or the tick is before the first of this process (a
        restarted follower's) and after the run's start."""
        if (j, k) in self.given_up:
            return "late"
        if (j, k) in self.down or (self.first is not None and 0 <= k < self.first):
            return None
        return "stale"

    def receive(self, key_id: int | None, msg: NbrData, tick: int | None) -> str | None:
        """Keep j's data of tick ``msg.k``; or the cause it is dropped: ``sender`` (not on its
        sender's key, or not a neighbour), ``tick`` (beyond the next tick; ``tick`` is the tick
        this follower computes next, None before its first inbox), ``late`` (the law went without
        it: network links), ``duplicate``. Data of a tick already computed that the law did not
        ask for (its link was down then) is let go without a count: it crossed no live link."""
        if key_id is None or msg.src != key_id or msg.src not in self.data:
            return "sender"
        if tick is not None and msg.k > tick + 1:
            return "tick"
        if tick is not None and msg.k < tick - self.max_delay:
            return "late" if (msg.src, msg.k) in self.given_up else None
        store = self.data[msg.src]
        if msg.k in store:
            return None if msg.again else "duplicate"  # (sent again for a rejoined neighbour)
        store[msg.k] = msg
        return None

    def wanted(self, box: Inbox) -> list[tuple[int, int]]:
        """(j, tick) of every datum the law of tick ``box.k`` gets: one per live link."""
        if not box.delayed:
            k = box.k
            return [
                (j, k) for j, code in zip(self.neighbours, box.links, strict=False) if code == UP
            ]
        lag = dict(box.delayed)
        return [
            (j, box.k - lag.get(j, 0))
            for j, code in zip(self.neighbours, box.links, strict=False)
            if code == UP
        ]

    def missing(self, box: Inbox) -> list[int]:
        """The neighbours whose datum for this tick has not arrived (yet)."""
        data = self.data
        if not box.delayed:  # (the common case in one pass: it runs after every input)
            k = box.k
            return [
                j
                for j, code in zip(self.neighbours, box.links, strict=False)
                if code == UP and k not in data[j]
            ]
        return [j for j, t in self.wanted(box) if t not in data[j]]

    def deliver(self, box: Inbox, unheard: Iterable[int] = (), gone: Iterable[int] = ()) -> Inbox:
        """The inbox as the law takes it: ``nbrs`` the rows of the data that crossed a live link
        (and arrived: ``unheard`` are the neighbours whose data is taken as lost, cause
        ``network``; ``gone`` those whose process left before it sent it, cause ``lost``),
        ``delayed`` those of them that are of tick k - n. Counts what does not reach the law, by
        cause; forgets data no later tick can ask for."""
        rows: list[list[float]] = []
        delayed: list[tuple[int, int]] = []
        lag = dict(box.delayed) if box.delayed else {}
        lost = set(unheard)
        left = set(gone)
        data, counts = self.data, self.unheard
        if self.first is None:
            self.first = box.k
        for j, code in zip(self.neighbours, box.links, strict=False):
            if code != UP:
                counts[CAUSES[code]] += 1
                self.down.add((j, box.k))
                continue
            if j in left:
                counts[CAUSES[LOST]] += 1
                continue
            n = lag.get(j, 0)
            got = data[j].get(box.k - n)
            if got is None or j in lost:
                counts[CAUSE_NETWORK] += 1
                self.network_from[j] += 1
                self.given_up.add((j, box.k - n))
                continue
            rows.append(got.row())
            if n:
                delayed.append((j, n))
        self.forget(box.k + 1)
        return heard_inbox(box, rows, tuple(delayed))

    def forget(self, next_tick: int) -> None:
        """Drop the data older than tick ``next_tick`` - max_delay (no later tick asks for it)."""
        oldest = next_tick - self.max_delay
        for store in self.data.values():
            for t in [t for t in store if t < oldest]:
                del store[t]
        if self.given_up:
            self.given_up = {
                (j, t) for j, t in self.given_up if t >= oldest - 50
            }  # a late one counts
        if len(self.down) > 64 * max(len(self.neighbours), 1):
            self.down = {(j, t) for j, t in self.down if t >= oldest - 50}
