"""Several benchmark processes on one GPU: they compile and warm up at the same time, then time
one after the other (``bench_train.py --take-turns FOLDER --parties N``).

A variant of the training step compiles for ~250 s on the device's CPU before its ~5 s of timed
steps, and a device call lasts 600 s: one variant after the other, two fit a call. Run side by
side, the compiles share the host's 16 cores, and no timed step may overlap another process's
GPU work. So each party:

1. writes ``<pid>.started`` in ``FOLDER`` when it begins (:meth:`TimingTurns.start`);
2. when warmed up, writes ``<pid>.ready`` and waits until ``parties`` parties have started and
   every one of them is ready or finished (a party that fails writes ``<pid>.done`` on its way
   out, so the others do not wait for it);
3. then takes an exclusive lock on ``FOLDER/turn.lock`` (``fcntl.flock``) and keeps it until
   it has timed, profiled and written its result (:meth:`TimingTurns.finish`). While one party
   times, the others are blocked on the lock: no GPU work, no host work.

A party waits at most ``timeout_s`` for the others (then it takes its turn anyway, and says so).
"""
from __future__ import annotations

import fcntl
import os
import time
from pathlib import Path

__all__ = ["TimingTurns"]


class TimingTurns:
    def __init__(self, folder: str | os.PathLike, parties: int, *, timeout_s: float = 900.0,
                 poll_s: float = 0.5) -> None:
        if int(parties) < 1:
            raise ValueError(f"TimingTurns: parties must be >= 1, got {parties}")
        self.folder = Path(folder)
        self.parties = int(parties)
        self.timeout_s = float(timeout_s)
        self.poll_s = float(poll_s)
        self.name = str(os.getpid())
        self._lock = None
        self.report: dict = {"parties": self.parties}

    def _mark(self, what: str) -> None:
        (self.folder / f"{self.name}.{what}").write_text(f"{time.time()}\n")

    def _names(self, what: str) -> set[str]:
        return {p.name[: -len(what) - 1] for p in self.folder.glob(f"*.{what}")}

    def start(self) -> "TimingTurns":
        self.folder.mkdir(parents=True, exist_ok=True)
        self._mark("started")
        return self

    def waiting_for(self) -> int:
        """Parties not yet ready: those not started yet, and those started but neither ready nor done."""
        started = self._names("started")
        settled = self._names("ready") | self._names("done")
        return max(0, self.parties - len(started)) + len(started - settled)

    def take(self) -> None:
        """Wait for the others to be warmed up, then for the lock. Idempotent: a second call (the
        next ``--paths`` entry) keeps the turn it holds."""
        if self._lock is not None:
            return
        self._mark("ready")
        t0 = time.monotonic()
        while self.waiting_for() and time.monotonic() - t0 < self.timeout_s:
            time.sleep(self.poll_s)
        self.report["barrier_timed_out"] = bool(self.waiting_for())
        if self.report["barrier_timed_out"]:
            print(f"timing turns: {self.waiting_for()} of {self.parties} parties not ready after "
                  f"{self.timeout_s:.0f} s; timing anyway (their GPU work may overlap these steps)", flush=True)
        self.report["barrier_s"] = time.monotonic() - t0
        t1 = time.monotonic()
        self._lock = open(self.folder / "turn.lock", "a+")
        fcntl.flock(self._lock.fileno(), fcntl.LOCK_EX)
        self.report["lock_wait_s"] = time.monotonic() - t1
        self.report["turn"] = len(self._names("timed")) + 1  # 1 = the first to time
        self._mark("timed")

    def finish(self) -> None:
        """Give the turn back (after the result is written) and mark this party finished."""
        try:
            self._mark("done")
        finally:
            if self._lock is not None:
                fcntl.flock(self._lock.fileno(), fcntl.LOCK_UN)
                self._lock.close()
                self._lock = None
