"""Export an H5MD trajectory to GSD, which OVITO and HOOMD read directly.

GSD boxes are triclinic with tilt factors: a point's image across y is
shifted in x by xy·L. The Lees–Edwards box with offset Δ is the triclinic
box with xy = Δ/L (the image of the box above is displaced by Δ), so each
frame carries ``configuration.box = [L, L, L, Δ/L, 0, 0]``. GSD boxes are
centred on the origin: positions are shifted by −L/2 and wrapped into the
tilted cell.
"""

from __future__ import annotations

import contextlib
import os

import h5py
import numpy as np


class ExportError(OSError):
    """The output could not be written (its message is one line)."""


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
    """Write every trajectory frame of ``h5_path`` to ``gsd_path``.

    The frames go to a temporary file next to ``gsd_path``, renamed over it
    once complete: a failure leaves ``gsd_path`` as it was, and the input is
    never opened for writing. ``gsd_path`` naming the input is refused.
    Returns the number of frames."""
    import gsd.hoomd

    h5_path, gsd_path = os.fspath(h5_path), os.fspath(gsd_path)
    if os.path.realpath(h5_path) == os.path.realpath(gsd_path) or (
            os.path.exists(gsd_path) and os.path.samefile(h5_path, gsd_path)):
        raise ValueError(f"{gsd_path}: is the input file; choose another output")
    folder = os.path.dirname(os.path.abspath(gsd_path))
    tmp = os.path.join(folder, "." + os.path.basename(gsd_path) + ".partial")
    try:
        n = _export(h5_path, tmp, gsd.hoomd)
        try:
            os.replace(tmp, gsd_path)
        except OSError as err:
            raise ExportError(f"{gsd_path}: cannot write: {err.strerror or err}") from None
    except BaseException:  # the input unreadable (as it is) or the output unwritable (ExportError)
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise
    return n


@contextlib.contextmanager
def _writing(path):
    try:
        yield
    except OSError as err:
        raise ExportError(f"{path}: cannot write: {err.strerror or err}") from None


def _export(h5_path, gsd_path, hoomd):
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
        with _writing(gsd_path):
            out = hoomd.open(gsd_path, mode="w")
        try:
            for t in range(n_frames):
                L = float(edges[t][0, 0])
                offset = float(offsets[t])
                frame = hoomd.Frame()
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
                with _writing(gsd_path):
                    out.append(frame)
        finally:
            with _writing(gsd_path):
                out.close()
    return n_frames
