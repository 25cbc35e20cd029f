"""Fingerprints of the engine's results under many configurations, for
telling whether a change of the engine's code changed any bit of them.

    PYTHONPATH=/path/to/other/tree python scripts/dev/same_bits.py --out a.json
    python scripts/dev/same_bits.py --out b.json --compare a.json

Each case relaxes, then shears, a batch of two N = 108 systems and hashes
the positions, contact numbers and reduced observables (their bytes) after
every segment. ``--compare`` names the cases whose fingerprints differ and
exits 1 if any does.
"""

import argparse
import hashlib
import itertools
import json
import sys

import numpy as np

import warpfoam as wf
from warpfoam.plan import Tuning


def fingerprint(sim, digest):
    digest.update(np.ascontiguousarray(sim.positions_host()).tobytes())
    digest.update(np.ascontiguousarray(sim.contact_numbers()).tobytes())
    for key, value in sorted(sim.observe().items()):
        digest.update(key.encode())
        digest.update(np.ascontiguousarray(np.asarray(value, dtype=np.float64)).tobytes())


def run_case(law, precision, integrator, tuning, device):
    config = wf.EngineConfig(law=law, precision=precision, integrator=integrator, dt=0.02, device=device,
                             observables=wf.ObservableSet(histogram=True, dissipation=True),
                             tuning=Tuning(**tuning))
    specs = [wf.SystemSpec(n_bubbles=108, gas_fraction=phi, seed=seed, shear_rate=0.05)
             for phi, seed in ((0.85, 1), (0.95, 2))]
    sim = wf.Simulation.from_specs(specs, config)
    digest = hashlib.sha256()
    sim.relax(40, time_step=0.05, max_displacement=0.05)
    fingerprint(sim, digest)
    for _ in range(3):
        sim.step(60)
        fingerprint(sim, digest)
    return digest.hexdigest()


CASES = {
    "plain": dict(graph=False, system_blocks=False, contact_masks=False, packed_gathers=False),
    "default": {},
    "blocks": dict(system_blocks=True),
    "masks_walk": dict(contact_masks=True, dissipative_stress="walk"),
    "packed": dict(packed_gathers=True, system_blocks=False),
    "folded": dict(list_rebuilds="device", system_blocks=False),
    "folded_packed": dict(list_rebuilds="device", system_blocks=False, packed_gathers=True),
    "block_rebuilds": dict(system_blocks=True, block_rebuilds=True, packed_gathers=True),
}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True)
    parser.add_argument("--compare")
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    results = {}
    for law, precision, integrator, (case, tuning) in itertools.product(
            ("approximate", "harmonic", "rigorous"), ("float32", "float64"), ("heun", "euler"), CASES.items()):
        key = f"{law}/{precision}/{integrator}/{case}"
        try:
            results[key] = run_case(law, precision, integrator, tuning, args.device)
        except (ValueError, TypeError) as error:  # a combination the engine refuses
            results[key] = f"refused: {error}"
        print(key, results[key][:16], flush=True)
    with open(args.out, "w") as f:
        json.dump(results, f, indent=1)
    if args.compare:
        with open(args.compare) as f:
            before = json.load(f)
        differ = [k for k in results if before.get(k) != results[k]]
        print(f"{len(results) - len(differ)} of {len(results)} cases the same" + (": differ: " + ", ".join(differ)
                                                                                 if differ else ""))
        sys.exit(1 if differ else 0)


if __name__ == "__main__":
    main()
