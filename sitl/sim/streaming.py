"""A run's summary from its rows as they come: bounded memory, the same numbers.

`record_of_rows` and `summarize` (`tandem.sitl.sim.summary`) read a run's rows whole. The
SITL recorder receives them block by block for hours of sim time; keeping every row of
every topic for them grew it by ~1.4 kB per physics step. `SummaryStream` keeps only what
those two read, as the rows come (`add`):

- /relative: t_s and exy_m of every row (16 B per physics step), appended to an unnamed
  temporary file (`RelativeSeries`; in memory only one first t_s per `BLOCK_ROWS` rows):
  the error statistics need the whole series, and some of them (the second half, the
  tail's envelope windows) start where only the run's end tells;
- /contact: its first touchdown row and its first below-deck row (what `record_of_rows`
  reads of it);
- /landing: descents and aborts counted block by block (`landing_counts`, as the in-process
  engine counts them);
- /mavlink: per `process` code, its last row in t_s order (the greatest t_s, the later
  received of equal ones): what `port_drops` reads of /mavlink;
- every topic's row count (a run with no data names what did arrive).

`record` is the `RunRecord` `record_of_rows` makes of the whole rows, and `summary` the
dict `summarize` makes of it: every number bit for bit (tests/test_streaming_summary.py
compares them), because the statistics are computed from the file block by block with the
same floating-point operations in the same order: np.max per block; np.mean's pairwise
summation reproduced across blocks (`pairwise_sum`); the tail's envelope peaks
(`tandem.analysis.trend.classify_tail`, `tandem.analysis.envelope.envelope_rate`) by
np.maximum.at per block into the same windows, then the same fit on the same peaks.

/relative must come in t_s order (the recorder's join makes it so: each sim's rows are
taken only in order); a row that does not is not taken, and counted (`unordered`).
"""

from __future__ import annotations

import bisect
import math
import os
import tempfile
from typing import TYPE_CHECKING

import numpy as np

from tandem.analysis.envelope import fit_window_peaks
from tandem.analysis.logformat.schema import EVENT_BELOW_DECK, EVENT_TOUCHDOWN, TOPICS
from tandem.analysis.trend import FIT_WINDOWS, MIN_TAIL_WINDOWS, STEADY_RATE_PER_S, TailTrend

if TYPE_CHECKING:
    from tandem.sitl.sim.engine import RunRecord

__all__ = ["BLOCK_ROWS", "RelativeSeries", "SummaryStream", "pairwise_sum"]

BLOCK_ROWS = 1 << 15  # rows read back at a time (512 KiB of t_s, exy_m)
_PW_BLOCKSIZE = 128  # numpy's: a sum of at most this many is one unrolled loop
_REL = TOPICS["/relative"].columns
_T, _EXY = _REL.index("t_s"), _REL.index("exy_m")
_CONTACT_EVENT = TOPICS["/contact"].columns.index("event")
_LANDING = TOPICS["/landing"].columns
_MAV_PROCESS = TOPICS["/mavlink"].columns.index("process")


def pairwise_sum(block, lo: int, n: int, leaf: int | None = None) -> float:
    """np.add.reduce(x[lo:lo + n]) of a float64 array x read in pieces: block(i, m) gives
    x[i:i + m] (contiguous), for m ≤ leaf (None: `BLOCK_ROWS`).

    numpy sums a contiguous float64 array pairwise: n ≤ 128 values in one unrolled loop,
    more split in two at n2 = n // 2 rounded down to a multiple of 8, each half summed so,
    then added (`pairwise_sum` in numpy's loops_utils.h); the reduction starts from 0.0.
    A piece of at most `leaf` values (≥ 128) is summed by numpy itself, so the result is
    the same double, whatever the pieces (the sum of a piece is 0.0 + its pairwise sum,
    which is that sum for anything but -0.0: callers sum squares).
    """
    leaf = BLOCK_ROWS if leaf is None else leaf
    if leaf < _PW_BLOCKSIZE:
        raise ValueError(f"leaf must be at least {_PW_BLOCKSIZE}")
    if n <= leaf:
        return float(np.add.reduce(block(lo, n))) if n > 0 else 0.0
    n2 = n // 2
    n2 -= n2 % 8
    return pairwise_sum(block, lo, n2, leaf) + pairwise_sum(block, lo + n2, n - n2, leaf)


class RelativeSeries:
    """(t_s, exy_m) rows appended in t_s order to an unnamed temporary file; read back in
    blocks. In memory: the first t_s of every `BLOCK_ROWS` rows and the last row.

    dir: where the file is made (None: the system's temporary folder); it has no name, so
    it is gone when closed or when the process ends, however it ends.
    """

    def __init__(self, dir: str | os.PathLike | None = None) -> None:
        # (closed in close(); it has no name: gone with the process, however it ends)
        self._f = tempfile.TemporaryFile(dir=dir, prefix=".summary-", buffering=1 << 20)  # noqa: SIM115
        self.n = 0
        self._marks: list[float] = []  # t_s of rows 0, BLOCK_ROWS, 2 BLOCK_ROWS, ...
        self.last: np.ndarray | None = None  # the last row (t_s, exy_m)

    def append(self, t: np.ndarray, exy: np.ndarray) -> None:
        """Rows in t_s order, after those already appended (the caller checks)."""
        if not len(t):
            return
        rows = np.column_stack((t, exy)).astype(np.float64, copy=False)
        first = -self.n % BLOCK_ROWS  # the first of these rows that starts a block
        self._marks.extend(rows[first::BLOCK_ROWS, 0].tolist())
        self._f.write(rows.tobytes())
        self.n += len(rows)
        self.last = rows[-1].copy()

    def read(self, lo: int, m: int) -> np.ndarray:
        """Rows lo .. lo + m - 1, shape (m, 2)."""
        if m <= 0:
            return np.empty((0, 2))
        self._f.flush()
        data = os.pread(self._f.fileno(), 16 * m, 16 * lo)
        if len(data) != 16 * m:
            raise OSError(f"summary series: read {len(data)} of {16 * m} bytes")
        return np.frombuffer(data, dtype=np.float64).reshape(m, 2)

    def blocks(self, lo: int, hi: int):
        """(start index, rows) of rows lo .. hi - 1, at most BLOCK_ROWS at a time."""
        for i in range(lo, hi, BLOCK_ROWS):
            yield i, self.read(i, min(BLOCK_ROWS, hi - i))

    def first_index(self, x, *, strict: bool = False) -> int:
        """The first row whose t_s ≥ x (strict: > x), as np.searchsorted on t_s."""
        side = "right" if strict else "left"
        b = bisect.bisect_right(self._marks, x) if strict else bisect.bisect_left(self._marks, x)
        lo = max(0, (b - 1) * BLOCK_ROWS)  # the block before the first mark past x
        while lo < self.n:
            rows = self.read(lo, min(BLOCK_ROWS, self.n - lo))
            i = int(np.searchsorted(rows[:, 0], x, side=side))
            if i < len(rows):
                return lo + i
            lo += len(rows)
        return self.n

    def close(self) -> None:
        self._f.close()


class SummaryStream:
    """What the summary of a run needs of its rows, taken block by block (`add`); see the
    module docstring. `record` and `summary` as `record_of_rows` and `summarize`."""

    def __init__(self, dir: str | os.PathLike | None = None) -> None:
        self.relative = RelativeSeries(dir)
        self.counts = dict.fromkeys(TOPICS, 0)  # rows taken per topic
        self.unordered = 0  # /relative rows not after the last one (not taken)
        self.descents = self.aborts = 0
        self._touch: np.ndarray | None = None  # the first /contact touchdown row
        self._below: np.ndarray | None = None  # the first /contact below-deck row
        self._mav: dict[float, np.ndarray] = {}  # /mavlink process code → its last row

    def add(self, topic: str, rows: np.ndarray) -> None:
        """Rows of one topic (n, its columns), as received (each topic's in order)."""
        if not len(rows):
            return
        if topic == "/relative":
            rows = self._ordered(rows)
            self.relative.append(rows[:, _T], rows[:, _EXY])
        elif topic == "/contact":
            event = rows[:, _CONTACT_EVENT]
            if self._touch is None and np.any(event == EVENT_TOUCHDOWN):
                self._touch = rows[np.argmax(event == EVENT_TOUCHDOWN)].copy()
            if self._below is None and np.any(event == EVENT_BELOW_DECK):
                self._below = rows[np.argmax(event == EVENT_BELOW_DECK)].copy()
        elif topic == "/landing":
            from tandem.sitl.sim.engine import landing_counts

            d, a = landing_counts(rows)
            self.descents += d
            self.aborts += a
        elif topic == "/mavlink":
            for row in rows:  # (a few rows per sim second)
                code = float(row[_MAV_PROCESS])
                last = self._mav.get(code)
                if last is None or row[0] >= last[0]:  # (stable sort: the later of equal t_s)
                    self._mav[code] = row.copy()
        self.counts[topic] += len(rows)

    def _ordered(self, rows: np.ndarray) -> np.ndarray:
        t = rows[:, _T]
        prev = self.relative.last[0] if self.relative.last is not None else -math.inf
        ok = np.empty(len(t), dtype=bool)
        ok[0] = t[0] > prev
        ok[1:] = t[1:] > np.maximum.accumulate(np.maximum(t[:-1], prev))
        if ok.all():
            return rows
        self.unordered += int(np.sum(~ok))
        return rows[ok]

    def mavlink(self) -> np.ndarray:
        """Per process code, its last /mavlink row (what `port_drops` reads)."""
        ncol = len(TOPICS["/mavlink"].columns)
        return np.array(list(self._mav.values())).reshape(-1, ncol)

    def record(self, sc, engine: str, wall_s: float) -> RunRecord:
        """`record_of_rows` of every row added: the same record (its `rows` hold only the
        /contact rows it reads, /landing and /relative empty: `summary` is what reads them)."""
        from tandem.sitl.sim.summary import record_of_rows

        contact = [r for r in (self._touch, self._below) if r is not None]
        stub = {
            "/contact": np.array(contact).reshape(-1, len(TOPICS["/contact"].columns)),
            "/landing": np.empty((0, len(_LANDING))),
            "/relative": np.empty((0, len(_REL))),
        }
        rec = record_of_rows(sc, engine, stub, wall_s)
        rec.descents, rec.aborts = self.descents, self.aborts
        rel = self.relative
        rec.end_time_s = float(rel.last[0]) if rel.n else 0.0
        return rec

    def summary(self, rec: RunRecord, log_path: str | None, **kw) -> dict:
        """`summarize(rec, log_path, **kw)` with the error statistics of every /relative
        row added (rec: from `record`)."""
        from tandem.sitl.sim.summary import summarize

        out = summarize(rec, log_path, **kw)  # /relative empty: every other key
        rel = self.relative
        if not rel.n:
            return out
        n = rel.n
        t_last, e_last = rel.last[0], rel.last[1]
        peaks = [np.max(rows[:, 1]) for _, rows in rel.blocks(0, n)]
        half = rel.first_index(0.5 * t_last)  # t >= 0.5 * t[-1]: rows half .. n - 1
        t_free = rec.touchdown_time_s if rec.touchdown_time_s is not None else t_last
        free = rel.first_index(t_free, strict=True)  # t <= t_free: rows 0 .. free - 1
        window = max(20.0, 5.0 * rec.scenario.delay_s)
        tail = None
        if free >= 2:
            tail = self._tail(free, window, 0.5 * t_free, rec.diverged)
        trend = None if tail is None else tail.trend
        if trend is None:
            trend = "landed" if rec.touchdown_time_s is not None else "too short to tell"
        out.update({
            "final_xy_error_m": float(e_last),
            "max_xy_error_m": float(np.max(np.array(peaks))),
            "rms_xy_error_m": self._rms(0, n),
            "rms_xy_error_second_half_m": self._rms(half, n - half),
            "error_envelope_rate_per_s": None if tail is None else tail.rate_per_s,
            "trend": trend,
            "tail_amplitude_m": None if tail is None else tail.amplitude_m,
        })  # fmt: skip
        return out

    def _rms(self, lo: int, n: int) -> float:
        """float(np.sqrt(np.mean(exy[lo:lo + n] ** 2)))."""

        def squares(i: int, m: int) -> np.ndarray:
            return self.relative.read(i, m)[:, 1] ** 2

        total = np.float64(0.0 + pairwise_sum(squares, lo, n))
        return float(np.sqrt(total / np.intp(n)))

    def _tail(self, free: int, window_s: float, t_start_s: float, diverged: bool):
        """`classify_tail(t[:free], exy[:free], window_s, t_start_s=..., diverged=...)`."""
        rel = self.relative
        t_end = rel.read(free - 1, 1)[0, 0]  # t[-1] of the free rows (np.float64)
        if diverged:
            return TailTrend("diverged", None, None, window_s, float(t_end), float(t_end), 0)
        if not window_s > 0.0:
            return None
        start = float(t_start_s)
        n = int((t_end - start) // window_s)
        if n < MIN_TAIL_WINDOWS:
            return None
        k = min(n, max(FIT_WINDOWS, n // 2))
        last16 = rel.read(max(0, free - 16), min(16, free))[:, 0]
        fit_start = t_end - k * window_s - float(np.median(np.diff(last16)))
        fit = self._envelope(free, window_s, fit_start)
        if fit is None:
            return None
        amplitude = None
        for _, rows in rel.blocks(rel.first_index(t_end - window_s), free):
            last = np.abs(rows[:, 1])
            finite = last[np.isfinite(last)]
            if len(finite):
                m = float(np.max(finite))
                amplitude = m if amplitude is None else max(amplitude, m)
        rate, se, fit_t0, fit_t1, windows = fit
        if rate - 2.0 * se > STEADY_RATE_PER_S:
            trend = "diverging"
        elif rate + 2.0 * se < -STEADY_RATE_PER_S:
            trend = "converging"
        else:
            trend = "bounded"
        return TailTrend(trend, rate, amplitude, window_s, fit_t0, fit_t1, windows, se)

    def _envelope(self, free: int, window_s: float, t_start_s, floor: float = 1e-12):
        """`envelope_rate(t[:free], exy[:free], window_s, t_start_s)` as (rate, se,
        t_start_s, t_end_s, windows), or None."""
        rel = self.relative
        lo = rel.first_index(t_start_s)  # t >= t_start_s
        first = last = None  # (index, t) of the first and last row kept (|e| finite)
        for i, rows in rel.blocks(lo, free):
            fin = np.flatnonzero(np.isfinite(np.abs(rows[:, 1])))
            if len(fin):
                first = (i + int(fin[0]), rows[fin[0], 0])
                break
        if first is None:
            return None
        for i in range(free - 1, first[0] - 1, -BLOCK_ROWS):
            j = max(first[0], i - BLOCK_ROWS + 1)
            rows = rel.read(j, i - j + 1)
            fin = np.flatnonzero(np.isfinite(np.abs(rows[:, 1])))
            if len(fin):
                last = (j + int(fin[-1]), rows[fin[-1], 0])
                break
        if last[0] == first[0] or window_s <= 0:  # t.size < 2 (kept rows)
            return None
        t0, t1 = first[1], last[1]
        n_win = int((t1 - t0) // window_s)
        if n_win < 3:
            return None
        peaks = np.full(n_win, -np.inf)
        for _, rows in rel.blocks(first[0], last[0] + 1):
            e = np.abs(rows[:, 1])
            keep = np.isfinite(e)
            t, e = rows[keep, 0], e[keep]
            idx = np.minimum(((t - t0) // window_s).astype(int), n_win - 1)
            np.maximum.at(peaks, idx, e)
        slope, se = fit_window_peaks(peaks, float(t0), window_s, floor)  # envelope_rate's fit
        return slope, se, float(t0), float(t1), n_win

    def close(self) -> None:
        self.relative.close()
