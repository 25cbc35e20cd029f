"""How long a study has left: the work ahead of each run (its plan), what a
batch's steps cost as the batch measures them, and the ETA of a study's
progress line.

A run's work is its plan (``runner.plan``) from where it stands, piece by
piece: the steps of each segment, whether they relax or shear, and how many
steps lie between the ends of its chunks (its records, convergence checks,
frames, checkpoints; the runner's chunk cap). A batch advances all its runs
that take the same kind of step together: every relaxation first (the
batch advances the run furthest behind), then the shear, the cohort
shrinking as runs end; each chunk ends at the records of the run that
records most often. Its cost, fitted to its own chunks (:class:`StepCost`),
is per mode

    advance of a chunk   c + steps × (a + b × bubbles stepped)
    end of a chunk       e × members (their records and writes)

and, apart from the chunks, the end of a run (its last record, checkpoint,
plot: ``finish``), a new cohort (``rebuild``: an engine built from its
members' states, its first chunk) and the start of a batch (``start``, a
member). :func:`batch_seconds` plays a batch's future under that model;
:func:`eta_seconds` adds what is queued.
"""

from __future__ import annotations

import dataclasses
import heapq
import itertools
import math

import numpy as np

#: the modes a batch advances in, in the order it takes them
MODES = ("relax", "shear")


@dataclasses.dataclass(frozen=True)
class RunWork:
    """A run's plan as the progress model sees it: the planned steps of each
    segment (runner.plan), which are relaxations (they may end early: an
    equilibration that converges), N, the record interval and the steps
    between chunk ends in each segment (``chunks``; the record interval
    where not given). Runs of one ``kind`` (the same plan, N and records: in
    a grid, one rate) cost alike."""

    segments: tuple
    relax: tuple
    n_bubbles: int
    every: int = 1
    chunks: tuple = ()

    @classmethod
    def of(cls, scene):
        from .runner import CHUNK_BUBBLE_STEPS, plan

        rec = scene.record
        cap = max(1, CHUNK_BUBBLE_STEPS // max(1, scene.system.n_bubbles))
        chunks = []
        segs = plan(scene)
        for seg in segs:
            bounds = [cap, max(1, seg.steps)]
            if seg.record:
                bounds.append(rec.every)
            if rec.trajectory_every:
                bounds.append(rec.trajectory_every)
            if seg.mode == "relax" and seg.check_every:
                bounds.append(seg.check_every)
            if rec.checkpoint_every != "auto" and rec.checkpoint_every:
                bounds.append(int(rec.checkpoint_every))
            chunks.append(max(1, min(bounds)))
        return cls(tuple(seg.steps for seg in segs), tuple(seg.mode == "relax" for seg in segs),
                   scene.system.n_bubbles, rec.every, tuple(chunks))

    @property
    def kind(self):
        return (self.segments, self.relax, self.n_bubbles, self.every)

    @property
    def planned(self) -> int:
        return sum(self.segments)

    def relax_seen(self, progress):
        """(planned, used) steps of the relaxations a checkpoint at
        ``progress`` = (step, segment, k) has passed: steps the plan gave them,
        and steps they took (the plan's position less the steps done)."""
        step, segment, k = progress
        position = sum(self.segments[:segment]) + (k if segment < len(self.segments) else 0)
        planned = sum(n for n, r in zip(self.segments[:segment], self.relax[:segment]) if r)
        return planned, max(0, planned - (position - step))

    def pieces(self, progress, relax_fraction: float) -> list:
        """(mode, steps, steps between chunk ends) of each segment still to
        do from ``progress`` (None: not started), the relaxations ahead
        costing ``relax_fraction`` of their planned steps."""
        step, segment, k = progress or (0, 0, 0)
        out = []
        for i in range(segment, len(self.segments)):
            n, here = self.segments[i], (k if i == segment else 0)
            steps = max(0.0, relax_fraction * n - here) if self.relax[i] else float(n - here)
            if steps > 0:
                chunk = self.chunks[i] if self.chunks else self.every
                out.append(("relax" if self.relax[i] else "shear", steps, max(1, chunk)))
        return out

    def left(self, progress, relax_fraction: float) -> float:
        """Bubble-steps still to do from ``progress`` (None: not started), the
        relaxations ahead costing ``relax_fraction`` of their planned steps."""
        return sum(p[1] for p in self.pieces(progress, relax_fraction)) * self.n_bubbles


class StepCost:
    """A batch's cost, for the study's ETA, fitted to its own chunks mode by
    mode (relaxation, shear): a chunk's advance as c + steps × (a + b ×
    bubbles stepped), by least squares with each chunk's misfit a step
    weighed by its steps, and its end as e × members; c, a, b ≥ 0, and c (b)
    only once the chunks' steps (bubbles) differ enough to tell it from a.
    A batch's chunks lengthen as the runs recording most often end (which
    tells c, a launch and a host read a chunk, from a) and its cohorts
    shrink (which tells a, the cost of a step of few bubbles, from b, the
    cost a bubble). The chunks in which runs end give ``finish``, the
    seconds of a run's end beyond e (its last record, checkpoint and plot);
    a cohort's first chunk, beyond the fit, and its build give ``rebuild``.

    The first advance in each mode of an engine set-up in this process
    (``compiling``) is left out: it holds the compilation of its kernels
    (tens of seconds on a GPU with a cold kernel cache). One mode says
    little of the other: a relaxation's chunks are short (a convergence
    check every few steps), and on a GPU their cost is mostly the chunk's
    (launches, host reads), not its steps'. Where it is mostly its steps' (a
    CPU), ``shear_per_relax`` (a shear step's force evaluations over a
    relaxation step's one) prices the shear from the relaxation until the
    shear is timed. ``prior``: the fit of an earlier batch in this process,
    for what this one has not yet seen (a mode, a run's end, a new
    cohort)."""

    def __init__(self, prior: dict | None = None, shear_per_relax: float | None = None):
        self.prior = prior
        self.shear_per_relax = shear_per_relax
        # Σ 1/s, Σ 1, Σ n, Σ s, Σ s n, Σ s n², Σ t/s, Σ t, Σ n t, Σ t²/s over chunks of s steps, n bubbles, t seconds
        self._sums = {m: np.zeros(10) for m in MODES}
        self._spread = {m: [math.inf, 0.0, math.inf, 0.0] for m in MODES}  # min, max of steps; of bubbles
        self._ends = {m: np.zeros(2) for m in MODES}  # Σ members, Σ seconds at the ends of chunks no run ended in
        self._finishes = []  # (mode, members going on, runs ended, seconds of the chunk's end)
        self._rebuilds = []  # (mode, steps, bubbles, seconds: the build and the first advance)
        self._start = np.zeros(2)  # Σ seconds, Σ members of batch starts

    def add(self, n_bubbles, steps, seconds, *, mode="shear", members=0, end_seconds=0.0, finished=0,
            first=False, compiling=False, build_seconds=0.0):
        """One chunk: ``steps`` steps of ``n_bubbles`` bubbles in ``seconds``
        (the advance), then ``end_seconds`` for its ``members``' records and
        writes, ``finished`` of them ending their runs there; ``first``: a
        new cohort's first advance (built in ``build_seconds``);
        ``compiling``: the first advance of this engine set-up in ``mode``."""
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if compiling:
            return
        if first:
            if steps > 0:
                self._rebuilds.append((mode, steps, float(n_bubbles), seconds + build_seconds))
        elif steps > 0 and seconds > 0:
            s, n, t = float(steps), float(n_bubbles), float(seconds)
            self._sums[mode] += (1 / s, 1, n, s, s * n, s * n * n, t / s, t, n * t, t * t / s)
            spread = self._spread[mode]
            spread[:] = [min(spread[0], s), max(spread[1], s), min(spread[2], n), max(spread[3], n)]
        if finished > 0:
            self._finishes.append((mode, members - finished, finished, float(end_seconds)))
        elif members > 0 and end_seconds > 0:
            self._ends[mode] += (members, end_seconds)

    def started(self, seconds, members):
        """A batch of ``members`` runs took ``seconds`` to its first advance
        (the runs' sessions, their engines of one system, the first cohort)."""
        if members > 0:
            self._start += (seconds, members)

    def _mode_fit(self, mode):
        """[c, a, b, e, bubbles] of ``mode`` (b None where the bubbles stepped
        never differed: a is then the pace a step, at the mean bubbles
        stepped), or None before a chunk."""
        g1s, g1, gn, gs, gsn, gsnn, ht_s, ht, hnt, q = self._sums[mode]
        if g1 <= 0:
            return None
        smin, smax, nmin, nmax = self._spread[mode]
        mean_n = gsn / gs
        gram = np.array([[g1s, g1, gn], [g1, gs, gsn], [gn, gsn, gsnn]])
        rhs = np.array([ht_s, ht, hnt])
        free = [1] + ([0] if smax >= 2 * smin else []) + ([2] if nmax >= 1.2 * nmin else [])
        best, best_x = math.inf, None
        for size in range(1, len(free) + 1):
            for subset in itertools.combinations(free, size):
                idx = list(subset)
                try:
                    x = np.linalg.solve(gram[np.ix_(idx, idx)], rhs[idx])
                except np.linalg.LinAlgError:
                    continue
                if np.any(x < 0):
                    continue
                residual = q - float(x @ rhs[idx])
                if residual < best - 1e-12 * abs(q):
                    best, best_x = residual, dict(zip(idx, x))
        if best_x is None:  # nothing non-negative: the mean pace a step
            best_x = {1: ht / gs}
        members, seconds = self._ends[mode]
        e = seconds / members if members > 0 else 0.0
        b = best_x.get(2, 0.0) if 2 in free else None
        return [float(best_x.get(0, 0.0)), float(best_x.get(1, 0.0)), None if b is None else float(b), float(e),
                float(mean_n)]

    def fit(self):
        """The cost model (a dict, as :func:`batch_seconds` takes it), or None
        before a chunk past the compiling ones."""
        modes = {m: self._mode_fit(m) for m in MODES}
        if all(v is None for v in modes.values()):
            return None
        prior = self.prior or {}
        out = {m: modes[m] if modes[m] is not None else prior.get(m) for m in MODES}
        if out["shear"] is None and out["relax"] is not None and self.shear_per_relax:
            c, a, b, e, n = out["relax"]
            k = self.shear_per_relax
            out["shear"] = [c, a * k, None if b is None else b * k, e, n]
        ended = sum(f[2] for f in self._finishes)
        spent = sum(t - going * (out[m][3] if out[m] else 0.0) for m, going, _, t in self._finishes)
        out["finish"] = max(0.0, spent / ended) if ended else float(prior.get("finish", 0.0))
        extra = [max(0.0, t - _advance_seconds(out[m], s, n)) for m, s, n, t in self._rebuilds if out[m]]
        out["rebuild"] = float(np.mean(extra)) if extra else float(prior.get("rebuild", 0.0))
        out["start"] = (float(self._start[0] / self._start[1]) if self._start[1] > 0
                        else float(prior.get("start", 0.0)))
        return out


def _advance_seconds(params, steps, bubbles):
    c, a, b, _, _ = params
    return c + steps * (a + (b or 0.0) * bubbles)


def _phase_seconds(members, c, a, b, e):
    """Seconds of one mode's phase: ``members`` lists of (steps, chunk) pieces
    with their bubbles, advanced together, each leaving as its steps end;
    and the cohorts built along the way (each time the cohort shrinks)."""
    runs = [(list(p), n) for p, n in members if p]
    if not runs:
        return 0.0, 0
    ends = []  # (step of the phase where the piece ends, run index, piece index)
    for r, (pieces, _) in enumerate(runs):
        at = 0.0
        for j, (steps, _) in enumerate(pieces):
            at += steps
            ends.append((at, r, j))
    ends.sort()
    current = [0] * len(runs)  # each run's piece under way
    alive = set(range(len(runs)))
    bubbles = sum(n for _, n in runs)
    t, pos, rebuilds = 0.0, 0.0, 0
    for at, r, j in ends:
        span = at - pos
        if span > 0 and alive:
            chunk = min(runs[i][0][current[i]][1] for i in alive)
            chunks = max(1.0, span / chunk)
            t += span * (a + b * bubbles) + chunks * (c + e * len(alive))
            pos = at
        current[r] = j + 1
        if current[r] >= len(runs[r][0]):
            alive.discard(r)
            bubbles -= runs[r][1]
            if alive:
                rebuilds += 1
    return t, rebuilds


def batch_seconds(members, cost, *, under_way=None) -> float | None:
    """Seconds a batch needs to end under ``cost`` (:meth:`StepCost.fit`), or
    None where it has work in a mode the model has not timed:
    ``members`` are (pieces, bubbles) of its runs still to end, pieces as
    :meth:`RunWork.pieces`. Every relaxation first, then the shear; the
    runs' ends (``finish`` each) and the cohorts built as the runs leave
    (``rebuild`` each). ``under_way``: the mode of the cohort under way (it
    needs no new cohort); None: a batch not started (``start`` a member).

    Where the bubbles stepped never differed (b unknown), the geometric mean
    of two bounds: a cost a step that does not fall as runs end (a GPU far
    from full), or one that falls in proportion to the bubbles stepped (a
    CPU)."""
    members = [(list(p), n) for p, n in members]
    if not members:
        return 0.0
    total = 0.0
    for mode in MODES:
        phase = [([(s, k) for m, s, k in pieces if m == mode], n) for pieces, n in members]
        if not any(p for p, _ in phase):
            continue
        params = cost.get(mode)
        if params is None:
            return None
        c, a, b, e, mean_n = params
        if b is not None:
            t, rebuilds = _phase_seconds(phase, c, a, b, e)
        else:
            keep, rebuilds = _phase_seconds(phase, c, a, 0.0, e)
            scale, _ = _phase_seconds(phase, c, 0.0, a / mean_n if mean_n > 0 else 0.0, e)
            t = math.sqrt(keep * scale) if keep > 0 and scale > 0 else max(keep, scale)
        total += t + cost.get("rebuild", 0.0) * (rebuilds + (0 if mode == under_way else 1))
    total += cost.get("finish", 0.0) * len(members)
    if under_way is None:
        total += cost.get("start", 0.0) * len(members)
    return total


def eta_seconds(finished, running, queued, slots: int, *, batched=False, batch_times=(), batched_runs=0,
                queued_batch_times=(), lanes=1) -> float | None:
    """Seconds left in a study.

    ``finished``: (kind, work, seconds) of the runs finished in this
    session; ``running``: (kind, left, since, from_checkpoint, done, busy) of
    each run under way: the work left as of its last position seen in this
    session (``from_checkpoint``: a checkpoint or a batch's progress file)
    or of its start, the seconds since then, and the work ``done`` in
    ``busy`` seconds of the run (its recent pace, :func:`recent_pace`);
    ``queued``: (kind, left) of each run not started. Work in bubble-steps
    (:meth:`RunWork.left`), kind :attr:`RunWork.kind`.

    A queued run takes what the finished runs of its kind took, in
    proportion to its work (start-up, records and all); a run of a kind none
    of which has finished, a + b × left (:func:`time_model`, over every run).
    A run under way takes left at its own pace (the seconds per bubble-step
    its checkpoint shows) less the time since that checkpoint (a + b × left
    less the time since its start, where none is seen yet). The
    answer is their sum over all ``slots``, and at least the longest of them
    (a study ends with its longest run). None before any work is seen.

    ``batched``: runs advance together in batches, ``lanes`` batches at a
    time (worker processes). ``batch_times``: the seconds left of each batch
    under way, from its own cost model (:func:`batch_seconds`; its
    ``batched_runs`` runs are not in ``running``); ``queued_batch_times``:
    those of the batches still to start (or started without a model of
    their own yet), priced by a batch's cost model; each starts on the
    first lane free. Queued runs not so priced, and
    batched runs under way without a model, follow the rules above, shared
    over the runs that advance at once; of the two bounds on such a batch —
    it keeps its bubble-steps per second (the sum of its runs' times) or its
    steps per second (the longest) — the geometric mean."""
    model = time_model([f[1:] for f in finished], [(r[4], r[5]) for r in running if r[4] > 0])
    if model is None:
        if not batch_times and not queued_batch_times:
            return None
        model = (0.0, 0.0)
    a, b = model
    per_kind = {}
    for kind, work, seconds in finished:
        w, t = per_kind.get(kind, (0.0, 0.0))
        per_kind[kind] = (w + work, t + seconds)
    waiting, under_way = [], []
    for kind, left in queued:
        w, t = per_kind.get(kind, (0.0, 0.0))
        waiting.append(t * left / w if w > 0 and t > 0 else a + b * left)
    for kind, left, since, from_checkpoint, done, busy in running:
        own = busy / done if from_checkpoint and done > 0 and busy > 0 else b  # its own pace, where seen
        under_way.append(max(0.0, (own * left if from_checkpoint else a + b * left) - since))
    times = waiting + under_way
    batch_times = [max(0.0, t) for t in batch_times]
    if not times and not batch_times and not queued_batch_times:
        return 0.0
    if batched and (under_way or batch_times or queued_batch_times):
        free = sorted(batch_times)[-max(1, lanes):]
        free = [0.0] * (max(1, lanes) - len(free)) + free
        heapq.heapify(free)
        for t in sorted(queued_batch_times, reverse=True):  # the longest first, each on the lane free first
            heapq.heappush(free, heapq.heappop(free) + max(0.0, t))
        scheduled = max(max(free), max(batch_times, default=0.0))
        if not times:
            return scheduled
        together = len(under_way) + batched_runs  # the runs that advance at once, in one batch or several
        after = sum(waiting) / max(1, together)
        known = scheduled + after
        if not under_way:
            return known
        lower = sum(times) / max(1, together)
        upper = max(under_way) + after
        return max(known, math.sqrt(lower * max(lower, upper)))
    return max(sum(times) / max(1, slots), max(times))


def run_order(runs) -> list:
    """The order runs are handed out in, from (id, kind, work left) triples:
    the longest first (a study ends with its longest run), except that the
    longest run of each kind (in a grid, of each rate) comes before all
    others, so that what each kind costs (its start-up, its records) is
    known early, for the ETA."""
    runs = sorted(runs, key=lambda r: -r[2])
    firsts, kinds = [], set()
    for run_id, kind, _ in runs:
        if kind not in kinds:
            kinds.add(kind)
            firsts.append(run_id)
    chosen = set(firsts)
    return firsts + [r[0] for r in runs if r[0] not in chosen]


def relax_fraction(observations) -> float:
    """The fraction of their planned steps that relaxations took, over
    (planned, used) pairs of :meth:`RunWork.relax_seen`; 1 before any has ended."""
    planned = sum(p for p, _ in observations)
    return sum(u for _, u in observations) / planned if planned > 0 else 1.0


def time_model(finished, running=()):
    """(a, b): a run takes a + b × work seconds (a: its start-up, end and
    files; b: seconds a bubble-step), fitted by least squares to the
    ``finished`` runs of this session, (work, seconds) pairs, once there are
    3 of them whose work differs by 2× or more (a clamped into [0, the
    shortest run], b then taken from the totals); before that a = 0 and b
    from the totals of the finished runs and of the checkpoints of
    ``running`` ones, (work seen, seconds it took) pairs. None without data."""
    import numpy as np

    w = np.array([f[0] for f in finished], dtype=float)
    t = np.array([f[1] for f in finished], dtype=float)
    if len(w) >= 3 and w.min() > 0 and w.max() >= 2 * w.min():
        (a, _), *_ = np.linalg.lstsq(np.stack([np.ones_like(w), w], axis=1), t, rcond=None)
        a = float(min(max(a, 0.0), t.min()))
        return a, float((t.sum() - a * len(t)) / w.sum())
    work = w.sum() + sum(r[0] for r in running)
    seconds = t.sum() + sum(r[1] for r in running)
    if work <= 0 or seconds <= 0:
        return None
    return 0.0, float(seconds / work)


#: seconds of a run's recent positions that give its pace (a batch speeds up
#: as its shorter runs end, and a run's pace since its start lags behind)
PACE_WINDOW = 30.0


def recent_pace(seen, n_bubbles, window=PACE_WINDOW):
    """(bubble-steps, seconds) between a run's last position seen and its
    earliest one within ``window`` seconds before it; (0, 0) where there
    are not two. ``seen``: (time, step) pairs in the order seen."""
    if len(seen) < 2:
        return 0.0, 0.0
    t1, s1 = seen[-1]
    earlier = [(t, st) for t, st in seen[:-1] if t >= t1 - window and t < t1] or [seen[-2]]
    t0, s0 = earlier[0]
    if s1 <= s0 or t1 <= t0:
        return 0.0, 0.0
    return float((s1 - s0) * n_bubbles), float(t1 - t0)
