"""Several runs in one engine: a batch of scenes of the same N and the same
static parameters stepped by the same launches, each writing the files it
writes alone.

Each run is an ordinary :class:`~warpfoam.runner.Runner` whose loop
(:meth:`Runner.loop`) asks for its chunks of steps instead of making them.
The batch gathers the runs that ask for the same kind of step — shear steps
(each system at its own rate), or relaxation steps of the same step size and
cap — into one :class:`~warpfoam.simulation.Simulation` (a *cohort*) and
advances them together by the shortest chunk any of them asked for; a run
whose chunk was longer goes on from where the batch stopped it, on the same
grid of records, frames and checks. Runs that ask for something else (a
relaxation that has converged while others go on, a halved relaxation step,
another stage) wait: the batch always advances the run furthest behind, with
every run that can share its launch.

A run that leaves the group — it converged, finished, or blew up — leaves
its state in the cohort's engine; the next cohort is built from the states
of its members (exactly: :meth:`Simulation.checkpoint_state`), so each run
gets the trajectory it gets alone up to the order of sums over partners
(the neighbour list is built afresh where a cohort is; with the adaptive
integrator, within its tolerance, since a batch's chunks end its steps
where a run alone might not: adaptive.py). Its files — the H5MD
file, the checkpoint, the plot, the lock — are those it writes alone, so
that it can be resumed alone or in another batch.

Each system's clock (``steps_done``, ``time``) is its own: a cohort keeps
every member's offset from the engine's clock, and the views it hands the
runners (:class:`SystemView`) read like a :class:`Simulation` of one system.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import signal
import threading
import time

import numpy as np

from .eta import RunWork, StepCost, batch_seconds, relax_fraction
from .guard import BlowUpError
from .progress import write_progress
from .simulation import Simulation


#: keys a batch's runs may differ in: what each system is (its gas fraction,
#: its radii and their seed), the output's name
SYSTEM_KEYS = ("gas_fraction", "seed", "distribution")
#: (engine set-up, mode) pairs this process has advanced a cohort in: the
#: first such advance compiles the set-up's kernels (Warp keeps them for the
#: process), which says nothing of the cost of the steps after it
_ADVANCED_SETUPS = set()
#: the newest cost fit of a batch in this process, by engine set-up (and
#: under None, of any): the prior of the next (eta.StepCost), which would
#: otherwise know nothing of a run's end or of a mode until it has seen one
_LAST_FIT = {}

#: batching policies: "rate" batches only runs whose plans are the same step
#: for step (so, in a study, runs at the same shear rates); "mixed" batches
#: every run of the same engine set-up, each system at its own rate and
#: stopping at its own strain
BATCH_BY = ("rate", "mixed")


def batch_key(scene, by: str = "rate") -> str:
    """A key equal for runs that can share one engine under policy ``by``.

    Runs that share a key have the same N and the same static parameters (law,
    time step, precision, observables, guard, device); under "rate" their
    protocols and records are the same too, so that they advance in lockstep.
    """
    if by not in BATCH_BY:
        raise ValueError(f"batch_by must be one of {', '.join(BATCH_BY)}, got {by!r}")
    data = scene.to_dict()
    for key in SYSTEM_KEYS:
        data["system"].pop(key, None)
    data["run"].pop("output", None)
    data["run"].pop("plot", None)
    data["record"].pop("checkpoint_every", None)
    if by == "mixed":
        data.pop("protocol")
        for key in ("every", "trajectory_every"):
            data["record"].pop(key, None)
    text = json.dumps(data, sort_keys=True, separators=(",", ":"), allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


# --- states of single systems ---------------------------------------------------

def join_states(states: list[dict]) -> dict:
    """One checkpoint state of B systems from B states of one system each
    (their clocks set to zero: a :class:`Cohort` keeps them)."""
    n = len(np.asarray(states[0]["radii"]).ravel())
    orders = []
    for b, s in enumerate(states):
        order = np.asarray(s.get("bubble_order", np.arange(n)), dtype=np.int64).ravel()
        orders.append(order + b * n)
    joined = {
        "positions": np.concatenate([np.asarray(s["positions"]).reshape(-1, 3) for s in states]),
        "radii": np.concatenate([np.asarray(s["radii"]).ravel() for s in states]),
        "bubble_order": np.concatenate(orders).astype(np.int32),
        "time": np.float64(0.0),
        "steps_done": np.int64(0),
        "n_systems": np.int64(len(states)),
    }
    for key in ("box_length", "strain", "offset64", "offset", "shear_rate", "relax_window"):
        joined[key] = np.concatenate([np.asarray(s[key]).ravel() for s in states])
    if all("adaptive_dt" in s for s in states):  # each system's next adaptive step
        joined["adaptive_dt"] = np.concatenate([np.asarray(s["adaptive_dt"]).ravel() for s in states])
    return joined


def slice_state(state: dict, b: int, n: int, *, steps_done: int, time: float) -> dict:
    """System ``b`` of a checkpoint state of several systems of ``n`` bubbles,
    as the checkpoint state of one system with its own clock."""
    rows = slice(b * n, (b + 1) * n)
    out = {
        "positions": np.asarray(state["positions"])[rows].copy(),
        "radii": np.asarray(state["radii"])[rows].copy(),
        "bubble_order": (np.asarray(state["bubble_order"])[rows] - b * n).astype(np.int32),
        "time": np.float64(time),
        "steps_done": np.int64(steps_done),
        "n_systems": np.int64(1),
    }
    for key in ("box_length", "strain", "offset64", "offset", "shear_rate", "relax_window", "adaptive_dt"):
        if key in state:
            out[key] = np.asarray(state[key])[b:b + 1].copy()
    return out


# --- a cohort and its views -------------------------------------------------------

class Cohort:
    """Members' systems in one engine, with each member's clock offset.

    Args:
        members: objects with a ``state`` (a one-system checkpoint state) and
            a ``view`` (:class:`SystemView`), rebound to this cohort.
        config: the engine's :class:`EngineConfig` (the same for all).
    """

    def __init__(self, members, config):
        self.members = list(members)
        states = [m.view.state_now() if m.view.cohort is not None else m.state for m in self.members]
        self.sim = Simulation.from_checkpoint_state(join_states(states), config)
        self.n = self.sim.n_per_system
        self.steps0 = np.array([int(s["steps_done"]) for s in states], dtype=np.int64)
        self.time0 = np.array([float(s["time"]) for s in states])
        # the largest |F_i| of each system's relaxation window so far (the
        # engine's own window is read after every advance and kept here)
        self.window = np.concatenate([np.asarray(s["relax_window"], dtype=np.float64).ravel() for s in states])
        self.sim.flags.window_max_force.zero_()
        self.generation = 0
        self.modes_advanced = set()  # the modes it has advanced in (StepCost's first advances)
        self._cache = {}
        for b, m in enumerate(self.members):
            m.view.bind(self, b)

    def _cached(self, key, compute):
        key = (self.generation,) + key
        if key not in self._cache:
            if len(self._cache) > 16:
                self._cache.clear()
            self._cache[key] = compute()
        return self._cache[key]

    def _sync_rates(self):
        rates = np.array([m.view.rate for m in self.members], dtype=np.float64)
        if not np.array_equal(rates, self.sim.shear_rate_host):
            self.sim.set_shear_rate(rates)
        return tuple(rates)

    def observe(self, wanted):
        rates = self._sync_rates()
        return self._cached(("observe", wanted, rates), lambda: self.sim.observe(wanted))

    def contact_numbers(self):
        return self._cached(("contacts",), self.sim.contact_numbers)

    def positions_engine(self):
        return self._cached(("positions",), self.sim.positions_engine)

    def checkpoint_state(self):
        return self._cached(("checkpoint",), self.sim.checkpoint_state)

    def state_of(self, b):
        state = self.checkpoint_state()
        out = slice_state(state, b, self.n, steps_done=int(self.sim.steps_done + self.steps0[b]),
                          time=float(self.sim.time + self.time0[b]))
        out["relax_window"] = self.window[b:b + 1].copy()
        return out

    def advance(self, mode, steps, time_step, max_displacement):
        """``steps`` steps of every member; returns the steps made (fewer
        where the guard tripped: then it raises BlowUpError with the system
        of this cohort, after the steps made are accounted)."""
        self._sync_rates()
        before = self.sim.steps_done
        try:
            if mode == "relax":
                self.sim.relax(steps, time_step=time_step, max_displacement=max_displacement)
            else:
                self.sim.step(steps)
        except BlowUpError as err:
            err.steps_made = self.sim.steps_done - before  # the state the engine kept
            raise
        finally:
            self.generation += 1
            if mode == "relax":
                self.window = np.maximum(self.window, self.sim.relax_window())
        return self.sim.steps_done - before


class SystemView:
    """System ``b`` of a cohort, read like a :class:`Simulation` of one system
    (every per-system array of length 1, its own clock). The runner's loop
    reads it; the batch advances the cohort."""

    def __init__(self, sim_alone: Simulation):
        self.cohort = None
        self.b = 0
        self.config = sim_alone.config
        self.device = sim_alone.device
        self.dtype = sim_alone.dtype
        self.n_per_system = self.n_total = sim_alone.n_per_system
        self.n_systems = 1
        self.skin = sim_alone.skin
        self.rate = float(sim_alone.shear_rate_host[0])
        self.profiler = None

    def bind(self, cohort, b):
        self.cohort, self.b = cohort, b

    # the clock and the rate
    @property
    def steps_done(self) -> int:
        return int(self.cohort.sim.steps_done + self.cohort.steps0[self.b])

    @property
    def time(self) -> float:
        return float(self.cohort.sim.time + self.cohort.time0[self.b])

    def set_shear_rate(self, rate):
        rate = np.asarray(rate, dtype=np.float64).ravel()
        if rate.size != 1 or not np.isfinite(rate[0]):
            raise ValueError(f"shear_rate must be one finite number, got {rate}")
        self.rate = float(rate[0])

    @property
    def shear_rate_host(self) -> np.ndarray:
        return np.array([self.rate])

    @property
    def box_length_host(self) -> np.ndarray:
        return self.cohort.sim.box_length_host[self.b:self.b + 1].copy()

    def offsets_host(self) -> np.ndarray:
        return self.cohort.sim.offsets_host()[self.b:self.b + 1]

    # reading
    def _row(self, values):
        return {key: (v[self.b:self.b + 1] if isinstance(v, np.ndarray) and v.ndim and v.shape[0] ==
                      self.cohort.sim.n_systems else v) for key, v in values.items()}

    def observe(self, wanted=None):
        out = self._row(self.cohort.observe(wanted or self.config.observables))
        out["time"] = np.array([self.time])
        return out

    def relax_window(self) -> np.ndarray:
        window = self.cohort.window[self.b:self.b + 1].copy()
        self.cohort.window[self.b] = 0.0
        return window

    def contact_numbers(self):
        return self.cohort.contact_numbers()[self.b:self.b + 1]

    def positions_engine(self):
        return self.cohort.positions_engine()[self.b:self.b + 1]

    def state_now(self) -> dict:
        return self.cohort.state_of(self.b)

    def checkpoint_state(self) -> dict:
        return self.state_now()

    def state(self) -> dict:
        s = self.state_now()
        return {"positions": np.asarray(s["positions"], dtype=np.float64).reshape(1, -1, 3),
                "radii": np.asarray(s["radii"], dtype=np.float64).reshape(1, -1),
                "box_length": s["box_length"], "strain": s["strain"], "shear_rate": self.shear_rate_host,
                "time": self.time, "steps_done": self.steps_done}


# --- the batch --------------------------------------------------------------------

class _Member:
    def __init__(self, index, runner):
        self.index = index
        self.runner = runner
        self.loop = None
        self.request = None
        self.view = None
        self.state = None
        self.config = None
        self.result = None  # the loop's return value
        self.error = None  # the exception that ended it
        self.position = None  # (step, segment, k) as of its last request
        self.work = None  # its plan, for the ETA (eta.RunWork)

    @property
    def active(self):
        return self.result is None and self.error is None

    def _note_position(self):
        if self.request is not None and self.request[0] == "advance" and self.view is not None \
                and self.view.cohort is not None:
            self.position = (self.view.steps_done, self.request[2], self.request[3])

    def send(self, reply=None, error=None):
        try:
            self.request = self.loop.throw(error) if error is not None else self.loop.send(reply)
            self._note_position()
        except StopIteration as end:
            self.result = end.value if end.value is not None else {}
            self.request = None
        except BaseException as err:  # noqa: BLE001 - this run's end, reported per run
            if isinstance(err, (KeyboardInterrupt, SystemExit)):
                raise
            self.error = err
            self.request = None


def _group_key(request):
    _, _, _, _, mode, _, time_step, max_displacement = request
    return ("relax", time_step, max_displacement) if mode == "relax" else ("shear",)


class Batch:
    """Runs :class:`~warpfoam.runner.Runner` s together (see the module).

    Args:
        runners: Runners of scenes with the same N and the same engine
            configuration (``batch_key(scene, "mixed")`` equal), each with
            ``handle_signals=False`` (the batch takes SIGINT/SIGTERM and
            passes them on). Runners whose :meth:`Runner.session` refuses to
            start (a lock, files in the way) are reported and left out.

        progress_seconds: at most this long between writes of each run's
            position (:func:`write_progress`); a batch writes its runs'
            records and checkpoints seldom (one write of B files costs B
            times one), and a study's progress line reads these instead.

    :meth:`run` returns, in the given order, ``(result, None)`` or
    ``(None, exception)`` for each runner. ``cohorts_built`` counts the
    engines it built.
    """

    def __init__(self, runners, *, progress_seconds=2.0):
        self.members = [_Member(i, r) for i, r in enumerate(runners)]
        self.cohorts_built = 0
        self.advances = 0
        self.progress_seconds = progress_seconds
        self._progress_written = time.perf_counter()
        self.cost = StepCost()
        self._mode = None  # the mode of the last advance (its cohort needs no new build)
        self._setup = None
        self.batch_id = f"{os.getpid()}-{id(self):x}"
        self._stop = None

    def _on_signal(self, signum, frame):
        if self._stop is None:
            self._stop = signum
            for m in self.members:
                m.runner.stop_signal = signum
        elif signum == signal.SIGINT:  # a second Ctrl-C: stop at once, after a write under way
            writing = [m.runner for m in self.members if m.runner._writing]
            for runner in writing:
                runner._abort_pending = True
            if not writing:
                raise KeyboardInterrupt

    @contextlib.contextmanager
    def _signals(self):
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        previous = {sig: signal.signal(sig, self._on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)

    def run(self):
        with contextlib.ExitStack() as stack, self._signals():
            t0 = time.perf_counter()
            started = []
            for m in self.members:
                try:
                    stack.enter_context(m.runner.session())
                except BaseException as err:  # noqa: BLE001
                    if isinstance(err, (KeyboardInterrupt, SystemExit)):
                        raise
                    m.error = err
                    continue
                m.loop = m.runner.loop()
                try:
                    m.request = next(m.loop)
                except StopIteration as end:
                    m.result = end.value or {}
                    continue
                except BaseException as err:  # noqa: BLE001
                    if isinstance(err, (KeyboardInterrupt, SystemExit)):
                        raise
                    m.error = err
                    continue
                started.append(m)
            self._start(started)
            self.cost.started(time.perf_counter() - t0, len(started))
            self._drive()
            fit = self.cost.fit()
            if fit is not None:
                _LAST_FIT[self._setup] = _LAST_FIT[None] = fit
        return [(m.result, m.error) for m in self.members]

    def _start(self, started):
        """Every run built its engine of one system ("attach"): one cohort of
        them all, then each goes on with its view of it."""
        configs = [m.request[1].config for m in started]
        for m, config in zip(started, configs):
            if config != configs[0]:
                raise ValueError(f"{m.runner.scene.source}: its engine set-up differs from "
                                 f"{started[0].runner.scene.source}'s: they cannot share a batch")
        for m in started:
            sim = m.request[1]
            m.state, m.config, m.view = sim.checkpoint_state(), sim.config, SystemView(sim)
            try:
                m.work = RunWork.of(m.runner.scene)
            except Exception:  # noqa: BLE001 - the ETA goes without this run's plan
                m.work = None
        if started:
            self._setup = repr(configs[0])
            self.cost.prior = _LAST_FIT.get(self._setup, _LAST_FIT.get(None))
            if str(started[0].view.device).startswith("cpu"):
                # a shear step evaluates the forces once a stage of its integrator, a relaxation step once
                self.cost.shear_per_relax = 2.0 if configs[0].integrator == "heun" else 1.0
            Cohort(started, started[0].config)
            self.cohorts_built += 1
        for m in started:
            m.send(m.view)

    def _drive(self):
        while True:
            waiting = [m for m in self.members if m.active and m.request is not None]
            if not waiting:
                return
            if self._stop is not None:
                for m in waiting:  # each stops where it stands, with a checkpoint
                    m.send(0)
                continue
            lead = min(waiting, key=lambda m: (m.request[2], m.request[3], m.index))
            key = _group_key(lead.request)
            group = [m for m in waiting if _group_key(m.request) == key]
            steps = min(m.request[5] for m in group)
            cohort = group[0].view.cohort
            building = time.perf_counter()
            if cohort.members != group or any(m.view.cohort is not cohort for m in group):
                cohort = Cohort(group, group[0].config)
                self.cohorts_built += 1
            self.advances += 1
            _, _, _, _, mode, _, time_step, max_displacement = lead.request
            first = mode not in cohort.modes_advanced
            cohort.modes_advanced.add(mode)
            setup = (self._setup, mode)
            compiling = setup not in _ADVANCED_SETUPS
            _ADVANCED_SETUPS.add(setup)
            self._mode = mode
            started = time.perf_counter()
            try:
                done = cohort.advance(mode, steps, time_step, max_displacement)
            except BlowUpError as err:
                self._blow_up(cohort, err)
                continue
            advanced = time.perf_counter()
            for m in group:
                m.send(done)
            # the chunk's cost, its steps apart from its members' records and writes, for the study's ETA
            self.cost.add(cohort.sim.n_total, done, advanced - started, mode=mode, members=len(group),
                          end_seconds=time.perf_counter() - advanced, finished=sum(not m.active for m in group),
                          first=first, compiling=compiling, build_seconds=started - building)
            if time.perf_counter() - self._progress_written >= self.progress_seconds:
                self._write_progress()

    def seconds_left(self, cost=None):
        """Seconds until this batch ends, by its cost model (eta.batch_seconds;
        the relaxations ahead at the share of their planned steps its runs'
        relaxations took); None while it has work in a mode not yet timed."""
        cost = self.cost.fit() if cost is None else cost
        if cost is None:
            return None
        seen = [m.work.relax_seen(m.position) for m in self.members if m.work is not None and m.position is not None]
        fraction = relax_fraction(seen)
        ahead = [(m.work.pieces(m.position, fraction), m.work.n_bubbles) for m in self.members
                 if m.active and m.work is not None and m.position is not None]
        return batch_seconds(ahead, cost, under_way=self._mode)

    def _write_progress(self):
        cost = self.cost.fit()
        if cost is not None:
            _LAST_FIT[self._setup] = _LAST_FIT[None] = cost
        left = self.seconds_left(cost)
        for m in self.members:
            if m.active and m.request is not None and m.request[0] == "advance":
                write_progress(m.runner.progress_path, step=m.view.steps_done, segment=m.request[2],
                               k=m.request[3], batch=self.batch_id, cost=cost, left=left)
        self._progress_written = time.perf_counter()

    def _blow_up(self, cohort, err):
        """The guard tripped in one system: it gets the error in its own
        numbering; the others' chunk ends where the engine kept the state."""
        culprit = cohort.members[err.system]
        offset = int(cohort.steps0[err.system])
        mine = BlowUpError(step=err.step + offset, system=0, bubble=err.bubble, cause=err.cause, value=err.value,
                           limit=err.limit, resumed_from=err.resumed_from + offset, hint=err.hint,
                           detail=err.detail)
        culprit.send(error=mine)
        for m in cohort.members:
            if m is not culprit and m.active:
                m.send(err.steps_made)
