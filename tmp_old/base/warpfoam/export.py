"""Export an H5MD trajectory to GSD, which OVITO and HOOMD read directly.

GSD boxes are triclinic with tilt factors: a point's image across y is
shifted in x by xy·L. The Lees–Edwards box with offset Δ is the triclinic
box with xy = Δ/L (the image of the box above is displaced by Δ), so each
frame carries ``configuration.box = [L, L, L, Δ/L, 0, 0]``. GSD boxes are
centred on the origin: positions are shifted by −L/2 and wrapped into the
tilted cell.
"""

from __future__ import annotations

import h5py
import numpy as np


def tilted_positions(positions, box_length, offset):
    """Positions in [0, L)³ with the Lees–Edwards offset, as coordinates of
    the centred triclinic GSD box (fractional coordinates in [−½, ½))."""
    L = box_length
    xy = offset / L
    p = np.asarray(positions, dtype=np.float64) - 0.5 * L
    # fractional coordinate along a = (L,0,0) in the tilted cell: (x − xy·y)/L
    sx = (p[:, 0] - xy * p[:, 1]) / L
    p[:, 0] -= L * np.floor(sx + 0.5)
    return p


def export_gsd(h5_path, gsd_path):
    """Write every trajectory frame of ``h5_path`` to ``gsd_path``."""
    import gsd.hoomd

    with h5py.File(h5_path, "r") as f:
        bubbles = f["particles/bubbles"]
        pos = bubbles["position"]
        n_frames = pos["step"].shape[0]
        if n_frames == 0:
            raise ValueError(f"{h5_path}: no trajectory frames to export")
        radii = bubbles["radius"][()]
        edges = bubbles["box/edges/value"]
        offsets = bubbles["box/lees_edwards_offset/value"]
        contacts = bubbles["contact_number/value"] if "contact_number" in bubbles else None
        with gsd.hoomd.open(gsd_path, mode="w") as out:
            for t in range(n_frames):
                L = float(edges[t][0, 0])
                offset = float(offsets[t])
                frame = gsd.hoomd.Frame()
                frame.configuration.step = int(pos["step"][t])
                frame.configuration.dimensions = 3
                frame.configuration.box = [L, L, L, offset / L, 0.0, 0.0]
                frame.particles.N = len(radii)
                frame.particles.position = tilted_positions(pos["value"][t], L, offset).astype(np.float32)
                frame.particles.diameter = (2.0 * radii).astype(np.float32)
                frame.particles.types = ["bubble"]
                frame.particles.typeid = np.zeros(len(radii), dtype=np.uint32)
                if contacts is not None:
                    frame.particles.charge = contacts[t].astype(np.float32)  # shown as a per-particle property
                out.append(frame)
    return n_frames
