"""Traces a batch's chunks and its cost fits for the ETA checks (scripts/dev/gpu_eta_check.sh,
cpu_eta_check.sh): on PYTHONPATH with WF_TRACE=PREFIX, each process appends its chunks
(time, bubbles, steps, seconds, the rest of StepCost.add's keywords) to PREFIX.<pid> and, at each
progress write, (time, the batch's fit, its seconds left) to PREFIX.fit.<pid>, as JSON lines."""

import json
import os
import time

if os.environ.get("WF_TRACE"):
    import warpfoam.batch as _batch
    import warpfoam.eta as _eta

    _prefix = os.environ["WF_TRACE"]
    _add = _eta.StepCost.add
    _write = _batch.Batch._write_progress

    def _traced_add(self, n_bubbles, steps, seconds, **kw):
        with open(f"{_prefix}.{os.getpid()}", "a") as f:
            f.write(json.dumps([time.time(), n_bubbles, steps, seconds, kw]) + "\n")
        return _add(self, n_bubbles, steps, seconds, **kw)

    def _traced_write(self):
        _write(self)
        with open(f"{_prefix}.fit.{os.getpid()}", "a") as f:
            f.write(json.dumps([time.time(), self.cost.fit(), self.seconds_left()]) + "\n")

    _eta.StepCost.add = _traced_add
    _batch.Batch._write_progress = _traced_write
