"""Traces a batch's chunks and its cost fits for the ETA check (scripts/dev/gpu_eta_check.sh):
on PYTHONPATH with WF_TRACE=PREFIX, each process appends its chunks to PREFIX.<pid> and its fits
(time, fit, seconds left) to PREFIX.fit.<pid>, as JSON lines."""
import os, json, time
if os.environ.get("WF_TRACE"):
    import warpfoam.eta as _e
    _orig = _e.StepCost.add
    _f = open(os.environ["WF_TRACE"] + f".{os.getpid()}", "a")
    def add(self, n_bubbles, steps, seconds, **kw):
        _f.write(json.dumps([time.time(), n_bubbles, steps, seconds, kw]) + "\n"); _f.flush()
        return _orig(self, n_bubbles, steps, seconds, **kw)
    _e.StepCost.add = add
    import warpfoam.batch as _b
    _ow = _b.Batch._write_progress
    _g = open(os.environ["WF_TRACE"] + f".fit.{os.getpid()}", "a")
    def wp(self):
        _ow(self)
        _g.write(json.dumps([time.time(), self.cost.fit(), self.seconds_left()]) + "\n"); _g.flush()
    _b.Batch._write_progress = wp
