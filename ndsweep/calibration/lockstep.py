"""Several fits side by side, their threshold requests batched into one request a round.

A least-squares fit asks for thresholds one small batch at a time (a point and its
forward-difference neighbours), far too few designs to fill the engine's lanes. `Lockstep`
runs each fit in a thread of its own; every request waits until each running fit has made
its next one, and the round's requests then go to the engine (`thresholds_of`, or a
`Memo` of it) as one batch. The rounds are deterministic: round r holds the r-th request
of every fit that makes one, in the fits' order, so the results do not depend on thread
timing.

`Memo` answers a condition asked before (by any fit of the run) from what it got then:
the engine is deterministic, and every request goes to it in blocks of the same shape
(`predict.BLOCK`), where a design's threshold does not depend on its batch-mates (tested).
A condition's first request may carry a guess of its threshold (`thresholds_of`'s
`hints`); where the climb is not monotone in the torque the threshold can depend on it, and
the memo keeps the first answer, so a run stays deterministic. A request may ask for
coarse thresholds (`thresholds_of`'s `coarse`: what ranks a fit's start grid): the memo
answers them from the full answers where it has those, and keeps the coarse ones apart,
so a full request never gets a coarse answer.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Hashable, Sequence
from typing import Generic, Protocol, TypeVar

import numpy as np

from ..engine.settings import SolverSettings
from .predict import FIT_SETTINGS, Condition, searched_coarsely, thresholds_of

T = TypeVar("T")


class Ask(Protocol):
    """What a task gets to ask for thresholds: conditions (and, optionally, a guess of
    each one's threshold [N m], NaN: none, `thresholds_of`'s `hints`; and whether each
    may be coarse, `thresholds_of`'s `coarse`) -> thresholds [N m]. An `Ask` given to
    `fit` or `Lockstep` must take both (a fit passes them)."""

    def __call__(
        self,
        conds: Sequence[Condition],
        hints: np.ndarray | None = None,
        coarse: np.ndarray | None = None,
    ) -> np.ndarray: ...


def _hints(conds: Sequence[Condition], hints: np.ndarray | None) -> np.ndarray:
    if hints is None:
        return np.full(len(conds), np.nan)
    hints = np.asarray(hints, dtype=float)
    if hints.shape != (len(conds),):
        raise ValueError(f"{hints.shape} hints for {len(conds)} conditions")
    return hints


def _coarse(conds: Sequence[Condition], coarse: np.ndarray | None) -> np.ndarray:
    if coarse is None:
        return np.zeros(len(conds), bool)
    coarse = np.asarray(coarse, dtype=bool)
    if coarse.shape != (len(conds),):
        raise ValueError(f"{coarse.shape} coarse flags for {len(conds)} conditions")
    return coarse


def _key(c: Condition) -> Hashable:
    rate = c.ramp_rate_Nm_s
    return (c.cart, c.step_height_m, c.input, None if math.isnan(rate) else rate)


class Memo:
    """An `Ask` that computes each distinct condition once: the first time it is asked
    for, in one `thresholds_of` batch with the others then new; later, from memory. A
    coarse request is answered with the full threshold where one is known (or where the
    engine would search it in full anyway, `searched_coarsely`: a ramp, the friction
    model); coarse thresholds are kept apart and never answer a full request."""

    def __init__(self, settings: SolverSettings = FIT_SETTINGS):
        self.settings = settings
        self._known: dict[Hashable, float] = {}
        self._rough: dict[Hashable, float] = {}
        self.computed = 0  # conditions sent to the engine (full or coarse)

    def __call__(
        self,
        conds: Sequence[Condition],
        hints: np.ndarray | None = None,
        coarse: np.ndarray | None = None,
    ) -> np.ndarray:
        keys = [_key(c) for c in conds]
        guess = _hints(conds, hints)
        asked = _coarse(conds, coarse)
        rough = np.array(
            [
                bool(a) and searched_coarsely(c, self.settings)
                for a, c in zip(asked, conds, strict=True)
            ],
            bool,
        )
        new: dict[tuple[Hashable, bool], tuple[Condition, float]] = {}
        for k, c, g, r in zip(keys, conds, guess, rough, strict=True):
            if k not in self._known and not (r and k in self._rough) and (k, r) not in new:
                new[k, bool(r)] = (c, g)
        # (a condition asked for in full too is not also searched coarsely)
        new = {(k, r): v for (k, r), v in new.items() if not (r and (k, False) in new)}
        if new:
            sims = thresholds_of(
                [c for c, _ in new.values()],
                self.settings,
                hints=[g for _, g in new.values()],
                coarse=[r for _, r in new],
            )
            for (k, r), sim in zip(new, sims.tolist(), strict=True):
                (self._rough if r else self._known)[k] = sim
            self.computed += len(new)
        return np.array(
            [
                self._known[k] if k in self._known or not r else self._rough[k]
                for k, r in zip(keys, rough, strict=True)
            ],
            dtype=float,
        )


class EngineAsk:
    """The engine as an `Ask`: `thresholds_of` with fixed settings."""

    def __init__(self, settings: SolverSettings):
        self.settings = settings

    def __call__(
        self,
        conds: Sequence[Condition],
        hints: np.ndarray | None = None,
        coarse: np.ndarray | None = None,
    ) -> np.ndarray:
        return thresholds_of(conds, self.settings, hints=hints, coarse=coarse)


class Lockstep(Generic[T]):
    """Run `tasks` (each a callable of an `Ask`) side by side; returns their results in
    order. The first task's exception, if any, is raised once every task has ended. Each
    round's batch goes to `ask` (default: `thresholds_of` with `settings`; with `ask`
    given, `settings` is not used)."""

    def __init__(self, settings: SolverSettings = FIT_SETTINGS, ask: Ask | None = None):
        self.settings = settings
        self._engine: Ask = ask if ask is not None else EngineAsk(settings)
        self._cv = threading.Condition()
        self._live = 0
        self._pending: dict[int, tuple[Sequence[Condition], np.ndarray, np.ndarray]] = {}
        self._answers: dict[int, np.ndarray | BaseException] = {}
        self._round = 0
        self.rounds = 0  # batched requests made (for reports and benchmarks)
        self.designs = 0  # conditions predicted

    def run(self, tasks: Sequence[Callable[[Ask], T]]) -> list[T]:
        if len(tasks) == 1:  # nothing to batch with: no thread
            return [tasks[0](self._direct)]
        results: list[T | None] = [None] * len(tasks)
        errors: list[BaseException | None] = [None] * len(tasks)
        self._live = len(tasks)

        def body(i: int) -> None:
            try:
                results[i] = tasks[i](
                    lambda conds, hints=None, coarse=None: self._ask(i, conds, hints, coarse)
                )
            except BaseException as e:  # re-raised by run, in task order
                errors[i] = e
            finally:
                self._leave()

        threads = [threading.Thread(target=body, args=(i,), daemon=True) for i in range(len(tasks))]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        for e in errors:
            if e is not None:
                raise e
        return results  # type: ignore[return-value]

    def _direct(
        self,
        conds: Sequence[Condition],
        hints: np.ndarray | None = None,
        coarse: np.ndarray | None = None,
    ) -> np.ndarray:
        self.rounds += 1
        self.designs += len(conds)
        return self._engine(conds, hints, coarse)

    def _ask(
        self,
        i: int,
        conds: Sequence[Condition],
        hints: np.ndarray | None,
        coarse: np.ndarray | None,
    ) -> np.ndarray:
        with self._cv:
            self._pending[i] = (conds, _hints(conds, hints), _coarse(conds, coarse))
            mine = self._round
            if len(self._pending) == self._live:
                self._flush()
            while self._round == mine:
                self._cv.wait()
            answer = self._answers.pop(i)
        if isinstance(answer, BaseException):
            raise answer
        return answer

    def _leave(self) -> None:
        with self._cv:
            self._live -= 1
            if self._pending and len(self._pending) == self._live:
                self._flush()

    def _flush(self) -> None:
        """Answer the round's requests with one batched request (under the lock: every other
        task is waiting for it)."""
        order = sorted(self._pending)
        batch = [c for i in order for c in self._pending[i][0]]
        hints = np.concatenate([self._pending[i][1] for i in order])
        coarse = np.concatenate([self._pending[i][2] for i in order])
        try:
            sims: np.ndarray | BaseException = self._direct(batch, hints, coarse)
        except BaseException as e:  # every task of the round gets it
            sims = e
        start = 0
        for i in order:
            n = len(self._pending[i][0])
            self._answers[i] = sims if isinstance(sims, BaseException) else sims[start : start + n]
            start += n
        self._pending.clear()
        self._round += 1
        self._cv.notify_all()
