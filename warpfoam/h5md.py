"""H5MD 1.1 output: trajectories and observables in one HDF5 file.

Layout written by :class:`H5MDWriter`::

    h5md/                      version = [1, 1]
      author/                  name
      creator/                 name = "warpfoam", version
    particles/bubbles/
      box/                     dimension = 3, boundary = [periodic] * 3
        edges/                 step, time, value (T, 3, 3)  rows = box vectors
                               a = (L, 0, 0), b = (Δ, L, 0), c = (0, 0, L)
        lees_edwards_offset/   step, time, value (T,)       Δ, in ⟨R⟩
      position/                step, time, value (T, N, 3)  in [0, L)³
      contact_number/          step, time, value (T, N)     (when asked)
      radius                   (N,)                         time-independent
    observables/
      <name>/                  step, time, value (T, …)     one per observable
    parameters/                the resolved scene (attributes, one group per
                               section, protocol/<k>), scene_toml, versions,
                               engine (what the engine made of "auto", e.g. skin)

Every time-dependent element has resizable, chunked datasets; the writer
appends and flushes as the run goes. ``trim`` cuts every element back to a
given length (used on resume).
"""

from __future__ import annotations

import getpass
import json

import h5py
import numpy as np

H5MD_VERSION = (1, 1)


def _create_element(group, name, sample_shape, dtype, *, unit=None, chunk_rows=None):
    element = group.create_group(name)
    sample_shape = tuple(sample_shape)
    rows = chunk_rows or max(1, min(1024, (1 << 18) // max(1, int(np.prod(sample_shape, dtype=np.int64)) * 8)))
    element.create_dataset("step", shape=(0,), maxshape=(None,), dtype=np.int64, chunks=(max(rows, 64),))
    element.create_dataset("time", shape=(0,), maxshape=(None,), dtype=np.float64, chunks=(max(rows, 64),))
    value = element.create_dataset("value", shape=(0,) + sample_shape, maxshape=(None,) + sample_shape,
                                   dtype=dtype, chunks=(rows,) + sample_shape)
    if unit:
        value.attrs["unit"] = unit
    return element


def _append(element, steps, times, values):
    """Append rows (one resize per dataset, whatever the number of rows)."""
    n, m = element["step"].shape[0], len(steps)
    if m == 0:
        return
    for name in ("step", "time", "value"):
        element[name].resize(n + m, axis=0)
    element["step"][n:] = steps
    element["time"][n:] = times
    element["value"][n:] = values


OBSERVABLE_UNITS = {
    "stress": "sigma/<R>", "stress_contact": "sigma/<R>", "stress_dissipative": "sigma/<R>",
    "stress_symmetric": "sigma/<R>", "shear_stress": "sigma/<R>", "n1": "sigma/<R>", "n2": "sigma/<R>",
    "pressure": "sigma/<R>", "viscosity": "sigma tau_d/<R>", "energy_per_bubble": "sigma <R>^2",
    "max_force": "sigma <R>", "dissipation_rate": "sigma <R>^2/tau_d", "strain": "1", "shear_rate": "1/tau_d",
}


def _write_attrs(group, data: dict):
    for key, value in data.items():
        if isinstance(value, dict):
            _write_attrs(group.create_group(key), value)
        elif isinstance(value, (list, tuple)) and value and all(isinstance(v, str) for v in value):
            group.attrs[key] = np.array(value, dtype=h5py.string_dtype())
        elif isinstance(value, (list, tuple)):
            group.attrs[key] = np.asarray(value, dtype=np.float64)
        else:
            group.attrs[key] = value


class H5MDWriter:
    """Writes one run's H5MD file.

    Args:
        path: the file, created anew (the caller decides about overwriting).
        n_bubbles: N.
        radii: (N,) radii, stored once.
        parameters: nested dict of the resolved scene (``Scene.to_dict()``).
        scene_toml: the same as TOML text.
        versions: e.g. {"warpfoam": "0.1.0", "warp": "1.19.0"}.
        engine: what the engine made of the scene's "auto" settings, e.g.
            {"skin": 0.3} (``parameters/engine``; not part of the scene).
        position_dtype: float32 or float64, as the engine computes.
        contact_numbers: whether trajectory frames carry contact numbers.
    """

    def __init__(self, path, *, n_bubbles, radii, parameters, scene_toml, versions, position_dtype,
                 contact_numbers=False, engine=None):
        self.path = path
        self.n = n_bubbles
        self.contact_numbers = contact_numbers
        with h5py.File(path, "w") as f:
            h5 = f.create_group("h5md")
            h5.attrs["version"] = np.array(H5MD_VERSION, dtype=np.int32)
            author = h5.create_group("author")
            try:
                author.attrs["name"] = getpass.getuser()
            except Exception:  # no user database (containers)
                author.attrs["name"] = "unknown"
            creator = h5.create_group("creator")
            creator.attrs["name"] = "warpfoam"
            creator.attrs["version"] = versions.get("warpfoam", "")
            bubbles = f.create_group("particles/bubbles")
            box = bubbles.create_group("box")
            box.attrs["dimension"] = np.int32(3)
            box.attrs["boundary"] = np.array(["periodic"] * 3, dtype=h5py.string_dtype())
            _create_element(box, "edges", (3, 3), np.float64, unit="<R>")
            _create_element(box, "lees_edwards_offset", (), np.float64, unit="<R>")
            _create_element(bubbles, "position", (n_bubbles, 3), position_dtype, unit="<R>")
            if contact_numbers:
                _create_element(bubbles, "contact_number", (n_bubbles,), np.int32)
            bubbles.create_dataset("radius", data=np.asarray(radii, dtype=np.float64)).attrs["unit"] = "<R>"
            f.create_group("observables")
            params = f.create_group("parameters")
            _write_attrs(params, {k: v for k, v in parameters.items() if k != "protocol"})
            stages = params.create_group("protocol")
            for k, stage in enumerate(parameters["protocol"]):
                _write_attrs(stages.create_group(str(k)), stage)
            params.create_dataset("scene_toml", data=scene_toml, dtype=h5py.string_dtype())
            versions_group = params.create_group("versions")
            for key, value in versions.items():
                versions_group.attrs[key] = value
            engine_group = params.create_group("engine")
            for key, value in (engine or {}).items():
                engine_group.attrs[key] = value
        self._file = None

    @classmethod
    def reopen(cls, path, *, contact_numbers=False):
        """A writer that appends to an existing file (after :func:`trim`)."""
        writer = cls.__new__(cls)
        writer.path = path
        writer.contact_numbers = contact_numbers
        writer._file = None
        with h5py.File(path, "r") as f:
            writer.n = int(f["particles/bubbles/radius"].shape[0])
        return writer

    # the file is opened only while writing, so that between writes it is
    # closed and consistent on disk whatever happens to the process
    def __enter__(self):
        self._file = h5py.File(self.path, "r+")
        return self

    def __exit__(self, *exc):
        self._file.flush()
        self._file.close()
        self._file = None

    def write_observables(self, records):
        """Append records: dicts with 'step', 'time' and observable arrays."""
        if not records:
            return
        obs = self._file["observables"]
        steps = [r["step"] for r in records]
        times = [r["time"] for r in records]
        for name in records[0]:
            if name in ("step", "time"):
                continue
            values = np.stack([np.asarray(r[name]) for r in records])
            if name not in obs:
                dtype = np.int32 if values.dtype.kind in "iu" else np.float64
                _create_element(obs, name, values.shape[1:], dtype, unit=OBSERVABLE_UNITS.get(name))
            _append(obs[name], steps, times, values)

    def write_frames(self, frames):
        """Append trajectory frames: dicts with step, time, positions (N, 3),
        box_length, offset and, when enabled, contact_number (N,)."""
        if not frames:
            return
        bubbles = self._file["particles/bubbles"]
        steps = [fr["step"] for fr in frames]
        times = [fr["time"] for fr in frames]
        edges = np.array([[[fr["box_length"], 0.0, 0.0], [fr["offset"], fr["box_length"], 0.0],
                           [0.0, 0.0, fr["box_length"]]] for fr in frames])
        _append(bubbles["box/edges"], steps, times, edges)
        _append(bubbles["box/lees_edwards_offset"], steps, times, np.array([fr["offset"] for fr in frames]))
        _append(bubbles["position"], steps, times, np.stack([fr["positions"] for fr in frames]))
        if self.contact_numbers:
            _append(bubbles["contact_number"], steps, times, np.stack([fr["contact_number"] for fr in frames]))

    def lengths(self) -> dict:
        """Rows in every time-dependent element, by path."""
        with h5py.File(self.path, "r") as f:
            return element_lengths(f)


def element_lengths(f) -> dict:
    out = {}

    def visit(name, obj):
        if isinstance(obj, h5py.Group) and "step" in obj and "value" in obj:
            out[name] = int(obj["step"].shape[0])

    f.visititems(visit)
    return out


def trim(path, lengths: dict):
    """Cut every time-dependent element back to ``lengths[path]`` rows (0 for
    elements created after those lengths were taken)."""
    with h5py.File(path, "r+") as f:
        for name, n in element_lengths(f).items():
            keep = lengths.get(name, 0)
            if keep < n:
                for ds in ("step", "time", "value"):
                    f[name][ds].resize(keep, axis=0)
            if keep == 0 and name.startswith("observables/") and name not in lengths:
                del f[name]


def read_parameters(path) -> dict:
    """The scene stored in ``parameters/`` back as plain data."""
    with h5py.File(path, "r") as f:
        return _read_attrs_tree(f["parameters"])


def _attr_value(v):
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.ndarray):
        return [_attr_value(x) for x in v.tolist()]
    if isinstance(v, np.generic):
        return v.item()
    return v


def _read_attrs_tree(group) -> dict:
    out = {}
    for key, value in group.attrs.items():
        out[key] = _attr_value(value)
    for key, item in group.items():
        if isinstance(item, h5py.Group) and key not in ("versions", "engine"):
            out[key] = _read_attrs_tree(item)
    if "protocol" in out:
        out["protocol"] = [out["protocol"][k] for k in sorted(out["protocol"], key=int)]
    return out


def summary(path) -> str:
    """A few lines on what a file holds."""
    lines = []
    with h5py.File(path, "r") as f:
        creator = f["h5md/creator"].attrs
        versions = dict(f["parameters/versions"].attrs) if "parameters/versions" in f else {}
        lines.append(f"{path}: H5MD {tuple(int(v) for v in f['h5md'].attrs['version'])}, written by "
                     f"{_attr_value(creator['name'])} {_attr_value(creator['version'])}"
                     + (f" (Warp {_attr_value(versions.get('warp', '?'))})" if versions else ""))
        sysp = f["parameters/system"].attrs
        law = f["parameters/law"].attrs
        dyn = f["parameters/dynamics"].attrs
        dist = sysp["distribution"] if "distribution" in sysp else json.dumps(
            {k: float(v) for k, v in f["parameters/system/distribution"].attrs.items()})
        lines.append(f"system: N = {int(sysp['n_bubbles'])}, phi = {float(sysp['gas_fraction'])}, "
                     f"distribution {_attr_value(dist)}, seed {int(sysp['seed'])}; law {_attr_value(law['name'])}, "
                     f"{_attr_value(dyn['integrator'])} dt = {float(dyn['dt'])}")
        stages = [_attr_value(f[f"parameters/protocol/{k}"].attrs["kind"]) for k in
                  sorted(f["parameters/protocol"], key=int)]
        lines.append(f"protocol: {' -> '.join(stages)}")
        pos = f["particles/bubbles/position"]
        n_frames = pos["step"].shape[0]
        if n_frames:
            lines.append(f"trajectory: {n_frames} frames, steps {int(pos['step'][0])}..{int(pos['step'][-1])}, "
                         f"time {pos['time'][0]:.4g}..{pos['time'][-1]:.4g}")
        else:
            lines.append("trajectory: none")
        obs = f["observables"]
        if len(obs):
            first = next(iter(obs.values()))
            names = ", ".join(sorted(obs))
            lines.append(f"observables: {first['step'].shape[0]} records: {names}")
            if "strain" in obs and obs["strain/value"].shape[0]:
                lines.append(f"strain: {obs['strain/value'][0]:.4g} .. {obs['strain/value'][-1]:.4g}")
        else:
            lines.append("observables: none")
    return "\n".join(lines)
