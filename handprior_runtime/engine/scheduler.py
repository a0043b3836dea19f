"""Continuous batching of diffusion windows: bookkeeping only, no tensors.

Every tick the scheduler picks which windows take one diffusion step together
(vLLM v1's ``schedule -> execute -> update`` loop): windows already running
step first, in the order they started, then waiting windows join in arrival
order up to ``max_batch``. A fresh batch is held back for at most
``max_wait_ms`` to let other streams' windows join; windows that are running
never wait. First-come order means no window is starved: a waiting window is
admitted as soon as earlier ones finish, and each running one finishes in a
bounded number of steps.
"""

from __future__ import annotations

import time
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from typing import Callable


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


class Scheduler:
    def __init__(self, config: SchedulerConfig = SchedulerConfig(), clock: Callable[[], float] = time.monotonic) -> None:
        self.config = config
        self._clock = clock
        self._waiting: deque[tuple[int, int, float]] = deque()  # (window id, steps, arrival)
        self._running: OrderedDict[int, int] = OrderedDict()  # window id -> steps left

    def submit(self, window_id: int, steps: int) -> None:
        if steps < 1:
            raise ValueError("a window needs at least one step")
        self._waiting.append((window_id, steps, self._clock()))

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
        return max(0.0, self._waiting[0][2] + self.config.max_wait_ms / 1000.0 - self._clock())

    def schedule(self) -> Plan:
        plan = Plan()
        plan.step = list(self._running)[: self.config.max_batch]
        room = self.config.max_batch - len(plan.step)
        if room > 0 and self._waiting:
            oldest = self._waiting[0][2]
            hold = (not self._running and len(self._waiting) < room
                    and self._clock() - oldest < self.config.max_wait_ms / 1000.0)
            if not hold:
                while self._waiting and room > 0:
                    wid, steps, _ = self._waiting.popleft()
                    self._running[wid] = steps
                    plan.start.append(wid)
                    plan.step.append(wid)
                    room -= 1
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

    def cancel(self, window_id: int) -> None:
        self._running.pop(window_id, None)
        self._waiting = deque(w for w in self._waiting if w[0] != window_id)
