"""A batch against its runs alone on one device: four runs of N = 256 (other
gas fractions, seeds and distributions, rates a decade apart, equilibrations
that end at different steps) run one by one and as one batch; prints, per
run, the largest relative difference of the recorded shear stress and of the
final positions, and the wall times of the two.

    python scripts/dev/batch_check.py --device cuda:0 --precision float32
"""

import argparse
import shutil
import tempfile
import time

import h5py
import numpy as np

from warpfoam.batch import Batch
from warpfoam.runner import Runner
from warpfoam.scene import scene_from_dict

SPECS = [(0.85, 0, 0.05, "wide"), (0.9, 1, 0.05, "narrow"), (0.95, 2, 0.1, "wide"), (0.8, 3, 0.01, "wide")]


def scene(phi, seed, rate, distribution, device, precision, strain):
    return scene_from_dict({
        "system": {"n_bubbles": 256, "gas_fraction": phi, "seed": seed, "distribution": distribution},
        "dynamics": {"dt": 0.02},
        "record": {"every": 10, "observables": ["stress", "energy", "contacts", "histogram"]},
        "run": {"device": device, "plot": False, "precision": precision, "output": f"r{seed}.h5md"},
        "protocol": [{"kind": "equilibrate", "tolerance": 0.05, "max_steps": 2000, "check_every": 50},
                     {"kind": "shear", "shear_rate": rate, "strain": strain, "warmup_strain": 0.05}],
    })


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--precision", default="float64")
    parser.add_argument("--strain", type=float, default=0.3)
    args = parser.parse_args()
    scenes = [scene(*s, args.device, args.precision, args.strain) for s in SPECS]
    folder = tempfile.mkdtemp(prefix="warpfoam-batch-check-")
    try:
        Runner(scenes[0], f"{folder}/warm", quiet=True).run()  # kernels compiled before the clocks start
        t0 = time.perf_counter()
        for s in scenes:
            Runner(s, f"{folder}/alone", quiet=True).run()
        t1 = time.perf_counter()
        outcomes = Batch([Runner(s, f"{folder}/batch", quiet=True, handle_signals=False) for s in scenes]).run()
        t2 = time.perf_counter()
        print(f"{args.device} {args.precision}: alone {t1 - t0:.2f} s, batch {t2 - t1:.2f} s")
        for s, (_, err) in zip(scenes, outcomes):
            if err is not None:
                print(f"  {s.output_name()}: the batch's run failed: {err}")
                continue
            with h5py.File(f"{folder}/alone/{s.output_name()}") as a, h5py.File(f"{folder}/batch/{s.output_name()}") as b:
                ta, tb = a["observables/shear_stress/value"][()], b["observables/shear_stress/value"][()]
                pa = a["particles/bubbles/position/value"][-1]
                pb = b["particles/bubbles/position/value"][-1]
                same_steps = np.array_equal(a["observables/shear_stress/step"][()], b["observables/shear_stress/step"][()])
            stress = np.max(np.abs(ta - tb)) / np.max(np.abs(ta))
            moved = np.max(np.abs(pa - pb))
            print(f"  phi={s.system.gas_fraction} rate={s.protocol[1].shear_rate}: records {len(ta)} (same steps: "
                  f"{same_steps}), max|dtau|/max|tau| = {stress:.3g}, max|dr| = {moved:.3g} <R>")
    finally:
        shutil.rmtree(folder, ignore_errors=True)


if __name__ == "__main__":
    main()
