"""Continuous batching of diffusion windows: bookkeeping only, no tensors.

Every tick the scheduler picks which windows take one diffusion step together
(vLLM v1's ``schedule -> execute -> update`` loop): windows already running
step first, in the order they started, then waiting windows join up to
``max_batch``. A fresh batch is held back for at most ``max_wait_ms`` to let
other streams' windows join; windows that are running never wait.

Waiting windows join in arrival order while there is room for all of them.
When there is not, room is shared fairly among *groups* (the server's
connections): one window of each group in turn, each group's in arrival
order, so a client that floods windows (or churns through sessions) takes its
share of the batch and no more. No window is starved: a waiting window is
admitted as soon as room frees, and each running one finishes in a bounded
number of steps.
"""

from __future__ import annotations

import time
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from typing import Callable, Hashable, Iterable, NamedTuple


@dataclass(frozen=True)
class SchedulerConfig:
    max_batch: int = 64  # windows per denoiser call (the CFG branch doubles the rows)
    max_wait_ms: float = 2.0  # how long a new window may wait for company


@dataclass
class Plan:
    start: list[int] = field(default_factory=list)  # windows that begin now (encode their condition first)
    step: list[int] = field(default_factory=list)  # every window taking a step, start ones included

    def __bool__(self) -> bool:
        return bool(self.step)


class _Waiting(NamedTuple):
    wid: int
    steps: int
    arrival: float
    group: Hashable


def fair_pick(waiting: Iterable[_Waiting], room: int) -> list[_Waiting]:
    """Up to ``room`` of ``waiting`` (in arrival order): one per group in turn,
    groups taken in the order of their oldest window; returned in arrival order."""
    queues: dict[Hashable, deque[_Waiting]] = {}
    for w in waiting:
        queues.setdefault(w.group, deque()).append(w)
    picked: list[_Waiting] = []
    while len(picked) < room and queues:
        for group in list(queues):
            if len(picked) == room:
                break
            q = queues[group]
            picked.append(q.popleft())
            if not q:
                del queues[group]
    return sorted(picked, key=lambda w: w.arrival)


class Scheduler:
    def __init__(self, config: SchedulerConfig = SchedulerConfig(), clock: Callable[[], float] = time.monotonic) -> None:
        self.config = config
        self._clock = clock
        self._waiting: deque[_Waiting] = deque()  # in arrival order
        self._running: OrderedDict[int, int] = OrderedDict()  # window id -> steps left

    def submit(self, window_id: int, steps: int, group: Hashable = None) -> None:
        if steps < 1:
            raise ValueError("a window needs at least one step")
        self._waiting.append(_Waiting(window_id, steps, self._clock(), group))

    @property
    def queue_depth(self) -> int:
        return len(self._waiting)

    @property
    def running(self) -> int:
        return len(self._running)

    def next_deadline(self) -> float | None:
        """Seconds until the oldest waiting window must start (None if none)."""
        if self._running or not self._waiting:
            return 0.0 if self._running else None
        return max(0.0, self._waiting[0].arrival + self.config.max_wait_ms / 1000.0 - self._clock())

    def schedule(self) -> Plan:
        plan = Plan()
        plan.step = list(self._running)[: self.config.max_batch]
        room = self.config.max_batch - len(plan.step)
        if room > 0 and self._waiting:
            oldest = self._waiting[0].arrival
            hold = (not self._running and len(self._waiting) < room
                    and self._clock() - oldest < self.config.max_wait_ms / 1000.0)
            if not hold:
                if len(self._waiting) <= room:
                    admitted = list(self._waiting)
                    self._waiting.clear()
                else:
                    admitted = fair_pick(self._waiting, room)
                    taken = {w.wid for w in admitted}
                    self._waiting = deque(w for w in self._waiting if w.wid not in taken)
                for w in admitted:
                    self._running[w.wid] = w.steps
                    plan.start.append(w.wid)
                    plan.step.append(w.wid)
        return plan

    def update(self, plan: Plan) -> list[int]:
        """Account one step for every window of ``plan``; returns the finished ones."""
        done = []
        for wid in plan.step:
            left = self._running[wid] - 1
            if left == 0:
                del self._running[wid]
                done.append(wid)
            else:
                self._running[wid] = left
        # Windows that ran this tick go to the back, so a full batch rotates
        # fairly among more running windows than max_batch.
        for wid in plan.step:
            if wid in self._running:
                self._running.move_to_end(wid)
        return done

    def cancel(self, window_ids: Iterable[int]) -> None:
        """Forget these windows, waiting or running (their session is gone)."""
        gone = set(window_ids)
        if not gone:
            return
        for wid in gone:
            self._running.pop(wid, None)
        if any(w.wid in gone for w in self._waiting):
            self._waiting = deque(w for w in self._waiting if w.wid not in gone)
