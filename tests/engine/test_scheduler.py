"""Continuous batching bookkeeping: no model, a fake clock."""

from __future__ import annotations

from handprior_runtime.engine.scheduler import Scheduler, SchedulerConfig


class Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


def test_a_lone_window_waits_at_most_max_wait_then_runs():
    clock = Clock()
    s = Scheduler(SchedulerConfig(max_batch=4, max_wait_ms=5.0), clock)
    s.submit(1, steps=2)
    assert not s.schedule()  # held back for company
    clock.now = 0.006
    plan = s.schedule()
    assert plan.start == [1] and plan.step == [1]


def test_new_windows_join_at_step_boundaries_and_finish_in_order():
    clock = Clock()
    s = Scheduler(SchedulerConfig(max_batch=8, max_wait_ms=0.0), clock)
    s.submit(1, steps=3)
    p = s.schedule()
    assert s.update(p) == []
    s.submit(2, steps=2)  # arrives mid-flight, joins the next step
    p = s.schedule()
    assert p.start == [2] and p.step == [1, 2]
    assert s.update(p) == []
    p = s.schedule()
    assert sorted(s.update(p)) == [1, 2]


def test_full_batches_admit_first_come_first_served_and_nobody_starves():
    clock = Clock()
    s = Scheduler(SchedulerConfig(max_batch=2, max_wait_ms=0.0), clock)
    for w in range(6):
        s.submit(w, steps=2)
    finished = []
    for _ in range(20):
        p = s.schedule()
        if not p:
            break
        assert len(p.step) <= 2
        finished += s.update(p)
    assert finished == [0, 1, 2, 3, 4, 5]


def test_running_windows_rotate_fairly_when_more_than_max_batch():
    clock = Clock()
    s = Scheduler(SchedulerConfig(max_batch=4, max_wait_ms=0.0), clock)
    for w in range(4):
        s.submit(w, steps=5)
    s.update(s.schedule())
    s._running[10] = 5  # more running than fit (e.g. max_batch lowered at runtime)
    seen = set()
    for _ in range(3):
        p = s.schedule()
        seen.update(p.step)
        s.update(p)
    assert 10 in seen


def test_when_room_is_short_each_group_gets_its_turn():
    """A group that floods the queue takes its share of the batch, not all of it."""
    clock = Clock()
    s = Scheduler(SchedulerConfig(max_batch=4, max_wait_ms=0.0), clock)
    for w in range(10):  # the churner's windows arrived first
        s.submit(w, steps=3, group="churner")
    s.submit(100, steps=3, group="canary")
    s.submit(101, steps=3, group="other")
    p = s.schedule()
    assert {100, 101} <= set(p.start) and len(p.start) == 4
    assert [w for w in p.start if w < 100] == [0, 1]  # the churner's oldest, in order


def test_one_group_alone_keeps_arrival_order():
    clock = Clock()
    s = Scheduler(SchedulerConfig(max_batch=2, max_wait_ms=0.0), clock)
    for w in range(5):
        s.submit(w, steps=1, group="a")
    order = []
    while s.queue_depth or s.running:
        order += s.update(s.schedule())
    assert order == [0, 1, 2, 3, 4]


def test_cancelled_windows_leave_waiting_and_running_at_once():
    clock = Clock()
    s = Scheduler(SchedulerConfig(max_batch=2, max_wait_ms=0.0), clock)
    for w in range(4):
        s.submit(w, steps=5, group=w % 2)
    s.update(s.schedule())
    assert s.running == 2 and s.queue_depth == 2
    s.cancel([0, 2, 99])  # one running, one waiting, one unknown
    assert s.running == 1 and s.queue_depth == 1
    p = s.schedule()
    assert 0 not in p.step and 2 not in p.step and set(p.step) == {1, 3}
