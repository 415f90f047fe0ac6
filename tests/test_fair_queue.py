"""The worker's batch queue: arrival order, per-device order, and who loses a batch when full."""

from __future__ import annotations

import collections

import numpy as np
import pytest

from service.fair_queue import _COMPACT_AT, FairQueue


def _drain(q: FairQueue) -> list[tuple[str, int]]:
    out = []
    while q:
        out.append(q.pop())
    return out


def test_batches_come_out_in_arrival_order() -> None:
    """Below the cap the queue is a FIFO: batches leave in the order they came, each device's in
    its own order."""
    q = FairQueue(100)
    arrivals = [("a", 1), ("a", 2), ("b", 1), ("c", 1), ("a", 3), ("b", 2)]
    for key, i in arrivals:
        assert q.push(key, i) is None
    assert len(q) == 6 and _drain(q) == arrivals
    with pytest.raises(IndexError):
        q.pop()


def test_when_full_the_flooding_device_loses_its_own_oldest() -> None:
    """A calm device's batch at the head of a full queue is spared while a flooder's batches
    arrive: each arrival pushes out the flooder's own oldest."""
    q = FairQueue(5)
    q.push("calm", 0)
    for i in range(4):
        q.push("flood", i)
    dropped = [q.push("flood", i) for i in range(4, 10)]
    assert dropped == ["flood"] * 6 and len(q) == 5
    assert _drain(q) == [("calm", 0), ("flood", 6), ("flood", 7), ("flood", 8), ("flood", 9)]


def test_devices_overloading_together_lose_their_oldest_as_from_one_fifo() -> None:
    """Ten devices at their fair share of a full queue: the oldest batch goes each time, so the
    queue keeps the newest thirty, whoever sent them."""
    q = FairQueue(30)
    for i in range(3):
        for d in range(10):
            q.push(f"dev{d}", i)
    dropped = [q.push(f"dev{d}", 3) for d in range(10)]
    assert dropped == [f"dev{d}" for d in range(10)] and len(q) == 30
    assert _drain(q) == [(f"dev{d}", i) for i in (1, 2, 3) for d in range(10)]


def test_a_spared_head_leaves_the_flooder_in_order() -> None:
    """Drops from the middle (the flooder's oldest, not the head) keep every device's batches in
    their order, and the count right; a calm batch that arrives below its share when nobody is
    above it goes the FIFO way (the oldest)."""
    q = FairQueue(4)
    q.push("calm", 0)
    q.push("flood", 0)
    q.push("flood", 1)
    q.push("flood", 2)
    assert q.push("flood", 3) == "flood"  # flood 0 goes, its entry stays behind calm's
    assert q.push("flood", 4) == "flood"  # flood 1
    assert _drain(q) == [("calm", 0), ("flood", 2), ("flood", 3), ("flood", 4)]
    q = FairQueue(2)
    q.push("x", 0)
    q.push("y", 0)
    assert q.push("z", 0) == "x"  # nobody above its share: the oldest goes
    assert _drain(q) == [("y", 0), ("z", 0)]
    assert q.discard_idle() == 3
    assert FairQueue(1).push("k", 0) is None
    with pytest.raises(ValueError):
        FairQueue(0)


def test_a_lane_that_never_empties_keeps_its_order_and_stays_bounded() -> None:
    """A device whose lane always holds a batch or more (served a few behind) for thousands of
    rounds: its batches come out in order, and the lane's storage does not grow with the rounds."""
    q = FairQueue(1000)
    rng = np.random.default_rng(4)
    expected: collections.deque[int] = collections.deque()
    for i in range(3):
        q.push("busy", i)
        expected.append(i)
    for i in range(3, 20000):
        q.push("busy", i)
        expected.append(i)
        while len(expected) > 1 and rng.random() < 0.5:
            assert q.pop() == ("busy", expected.popleft())
        if len(expected) > 6:
            assert q.pop() == ("busy", expected.popleft())
    lane = q._lanes["busy"]
    assert len(q) == lane.n == len(expected) >= 1
    assert len(lane.items) <= 2 * _COMPACT_AT + 8  # popped slots are dropped


@pytest.mark.parametrize("transient", [False, True])
def test_a_calm_device_at_the_head_is_spared_before_any_drop_has_named_the_flooder(transient: bool) -> None:
    """The flooder's batches fill the queue without a drop (the worker has just served the
    older ones), so no drop has yet seen it above its share; the calm device's oldest batch is
    at the head and its next one arrives: the flooder pays, not the calm device. (Before, the
    head went: a calm device's first batch lost in the aligner, 1 run in 8 of
    ``test_a_flooding_device_loses_its_own_batches_not_a_calm_ones``.)"""
    q = FairQueue(4, transient=transient)
    for i in range(4):
        q.push("flood", i)
    assert q.push("calm", 100) == "flood"  # the flooder's oldest goes (it holds the whole queue)
    for _ in range(3):
        assert q.pop()[0] == "flood"  # served: the calm batch is at the head
    for i in range(4, 7):
        assert q.push("flood", i) is None  # full again, with no drop
    assert q.push("calm", 101) == "flood"
    assert [q.pop() for _ in range(4)] == [("calm", 100), ("flood", 5), ("flood", 6), ("calm", 101)]


def test_crowded_by_one_tells_one_device_above_its_share_from_many_with_one_each() -> None:
    """What decides whether a device with nothing queued pushes (someone above their share pays)
    or loses its item at once (every device holds one: a client inventing names)."""
    one_each = FairQueue(4, transient=True)
    for i in range(4):
        one_each.push(f"name{i}", i)
    assert not one_each.crowded_by_one()
    flooded = FairQueue(4, transient=True)
    for i in range(4):
        flooded.push("flood", i)
    assert flooded.crowded_by_one()
    assert flooded.push("calm", 9) == "flood" and flooded.queued("calm") == 1


@pytest.mark.parametrize("transient", [False, True])
def test_a_random_mix_keeps_every_devices_order_and_a_transient_queue_keeps_no_empty_lane(transient: bool) -> None:
    """Pushes and pops at random into a small full queue, devices that send once among ones
    that send many, against a model: every device's items leave in order, nothing but the
    dropped goes missing, and a ``transient`` queue (the aligner's for devices not streaming
    yet, which a client inventing a name per batch fills) holds a lane only for a device with
    items queued, also when a lane is emptied by a drop and filled again by the same push."""
    rng = np.random.default_rng(11)
    q = FairQueue(8, transient=transient)
    sent: dict[str, list[int]] = collections.defaultdict(list)
    out: dict[str, list[int]] = collections.defaultdict(list)
    dropped: dict[str, int] = collections.defaultdict(int)
    for i in range(20000):
        key = f"once{i}" if rng.random() < 0.3 else f"dev{rng.integers(4)}"
        sent[key].append(i)
        victim = q.push(key, i)
        if victim is not None:
            dropped[victim] += 1
        while q and rng.random() < 0.45:
            k, item = q.pop()
            out[k].append(item)
        assert q.queued(key) == len(sent[key]) - len(out[key]) - dropped[key]  # what the aligner sorts by
        if transient:
            assert all(lane.n for lane in q._lanes.values())
    while q:
        k, item = q.pop()
        out[k].append(item)
    assert sum(dropped.values()) > 1000  # the cap was reached again and again
    for key, items in sent.items():
        got = out.get(key, [])
        assert got == sorted(got) and set(got) <= set(items)
        assert len(items) - len(got) == dropped.get(key, 0)  # what a device lost is what was dropped from it
    if transient:
        assert not q._lanes
    else:
        assert len(q._lanes) > 1000
