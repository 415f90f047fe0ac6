"""The worker's batch queue: served in arrival order, bounded, and fair in what it drops.

One FIFO whose overflow drops the oldest batch, whoever sent it, lets one device that floods
the bus starve the others: a calm device's batch reaches the head and is dropped as often as
a flooder's (measured: a device at 100 batches/s lost 61 of its 100 batches while another
flooded a 200-batch queue; ``tests/test_service_bus.py``,
``test_a_flooding_device_loses_its_own_batches_not_a_calm_ones``). Here:

- batches are served in arrival order, as from one FIFO (the same latency), and each device's
  batches wait in a lane of their own, in order (its filter needs them so);
- at ``cap`` queued batches the oldest batch goes, whole, unless its device holds less than
  its fair share of the queue (``cap`` over the devices with batches queued): then the oldest
  batch of a device above its share goes instead, the arriving batch's own device's if it is
  above, else the last one seen above its share on a push (and only when that one no longer
  is, the oldest after all). So a
  flooder loses its own batches and a calm device none; devices that overload together lose
  their oldest, exactly as from one FIFO.

The arrival order is a deque of lanes, one entry per batch queued; an entry whose batch went
to a drop is skipped, or serves its lane's next batch early (still in the lane's order). Every
push and pop is O(1) (amortised). A lane outlives its last batch (made once per device, not per
batch); ``discard_idle`` frees the empty ones, or, in a queue made ``transient``, a lane goes as
it empties (for devices that may send one batch each: a client inventing a name per batch). A lane is a list read from a head index, not a
deque: an empty deque keeps a 64-slot block (≈ 0.6 KB per device, a thousand devices' lanes
0.6 MB); an emptied list keeps nothing. Not thread-safe: the worker alone pushes and pops.
"""

from __future__ import annotations

import collections
from typing import Any

_COMPACT_AT = 32  # a lane's popped slots dropped once they are this many and half its list


class _Lane:
    """One device's queued items, oldest first: ``items[head:]``, ``n`` of them."""

    __slots__ = ("head", "items", "key", "n")

    def __init__(self, key: str) -> None:
        self.key = key
        self.items: list[Any] = []
        self.head = 0
        self.n = 0

    def popleft(self) -> Any:
        items, head = self.items, self.head
        item = items[head]
        self.n -= 1
        if not self.n:  # emptied: the list lets its storage go
            items.clear()
            self.head = 0
        elif head >= _COMPACT_AT and 2 * head >= len(items):  # a lane that never empties stays bounded
            del items[: head + 1]
            self.head = 0
        else:
            items[head] = None  # the batch's bytes go now, not when the lane empties
            self.head = head + 1
        return item


class FairQueue:
    """Arrival-order service, per-device lanes, at most ``cap`` items (module docstring)."""

    __slots__ = ("_busy", "_heavy", "_lanes", "_n", "_order", "_transient", "cap", "last_dropped")

    def __init__(self, cap: int, transient: bool = False) -> None:
        if cap < 1:
            raise ValueError("a queue needs room for one batch")
        self.cap = cap
        self._transient = transient  # a lane goes as it empties (its stale entries are skipped)
        self._lanes: dict[str, _Lane] = {}
        self._order: collections.deque[_Lane] = collections.deque()  # one entry per batch pushed
        self._busy = 0  # lanes with items
        self._heavy: _Lane | None = None  # the last lane seen above its share while full
        self._n = 0
        self.last_dropped: Any = None  # the item the last dropping ``push`` dropped

    def __len__(self) -> int:
        return self._n

    def __bool__(self) -> bool:
        return self._n > 0

    def queued(self, key: str) -> int:
        """How many items ``key``'s lane holds."""
        lane = self._lanes.get(key)
        return lane.n if lane is not None else 0

    def push(self, key: str, item: Any) -> str | None:
        """Queue ``item`` in ``key``'s lane; returns the key whose oldest item was dropped to
        make room, if one was (the item: ``last_dropped``)."""
        lane = self._lanes.get(key)
        if lane is None:
            lane = self._lanes[key] = _Lane(key)
        dropped = None
        if self._n >= self.cap:
            order = self._order
            head = order[0]
            while not head.n:  # entries whose batches went to drops
                order.popleft()
                head = order[0]
            busy, cap = self._busy, self.cap
            if head.n * busy >= cap:  # the oldest's device holds its share: it goes
                victim = head
                order.popleft()
            elif lane.n * busy >= cap:  # spare the calm device at the head; the arriving one pays
                victim = lane  # (and stays the one remembered above its share, below)
            else:  # both calm: the last device seen above its share pays, if it still is
                heavy = self._heavy
                if heavy is not None and heavy.n * busy >= cap:
                    victim = heavy
                else:
                    victim = head
                    order.popleft()
            self.last_dropped = victim.popleft()
            self._n -= 1
            if not victim.n:
                self._emptied(victim)
            dropped = victim.key
            if victim is lane and self._transient:
                self._lanes[key] = lane  # emptied by its own drop, and filled again now
        if not lane.n:
            self._busy += 1
        lane.items.append(item)
        lane.n += 1
        self._n += 1
        self._order.append(lane)
        if lane.n * self._busy >= self.cap:
            # remembered whether or not this push dropped: a flooder whose batches filled the
            # queue while the worker served the older ones has never been named by a drop, and
            # the calm device at the head would pay for it
            self._heavy = lane
        return dropped

    def crowded_by_one(self) -> bool:
        """Whether a device holds more than one item and more than its share, were one more
        device to queue: the last one seen above its share on a push, if it still is. Then a
        device with nothing queued should push (that device pays, ``push``) rather than lose
        its item at once, which is only fair when every device holds one (a client inventing a
        name per item)."""
        heavy = self._heavy
        return heavy is not None and heavy.n > 1 and heavy.n * (self._busy + 1) > self.cap

    def pop(self) -> tuple[str, Any]:
        """(key, item): the oldest item of the lane at the head of the arrival order.
        IndexError when empty."""
        if not self._n:
            raise IndexError("pop from an empty FairQueue")
        order = self._order
        lane = order.popleft()
        while not lane.n:  # entries whose batches went to drops
            lane = order.popleft()
        item = lane.popleft()
        self._n -= 1
        if not lane.n:
            self._emptied(lane)
        return lane.key, item

    def _emptied(self, lane: _Lane) -> None:
        self._busy -= 1
        if self._transient and self._lanes.get(lane.key) is lane:
            del self._lanes[lane.key]

    def clear(self) -> None:
        self._lanes.clear()
        self._order.clear()
        self._busy = 0
        self._heavy = None
        self._n = 0

    def discard_idle(self) -> int:
        """Free the lanes of devices with nothing queued (the service calls it now and then);
        returns how many went."""
        if not self._n:
            self._order.clear()  # only entries of dropped batches can be left
        waiting = {id(lane) for lane in self._order}
        idle = [key for key, lane in self._lanes.items() if not lane.n and id(lane) not in waiting]
        for key in idle:
            del self._lanes[key]
        if self._heavy is not None and not self._heavy.n:
            self._heavy = None
        return len(idle)
