"""H5MD 1.1 output: trajectories and observables in one HDF5 file.

Layout written by :class:`H5MDWriter`::

    h5md/                      version = [1, 1]
      author/                  name
      creator/                 name = "warpfoam", version
    particles/bubbles/
      box/                     dimension = 3, boundary = [periodic] * 3
        edges/                 step, time, value (T, 3, 3)  rows = box vectors
                               a = (L, 0, 0), b = (Δ, L, 0), c = (0, 0, L)
        lees_edwards_offset/   step, time, value (T,)       Δ
      position/                step, time, value (T, N, 3)  in [0, L)³
      contact_number/          step, time, value (T, N)     (when asked)
      radius                   (N,)                         time-independent
    observables/
      <name>/                  step, time, value (T, …)     one per observable
    parameters/                the resolved scene (attributes, one group per
                               section, protocol/<k>), scene_toml, versions,
                               engine (the execution plan: "auto" decided),
                               units, conventions, provenance

Units are reduced (lengths in ⟨R⟩, time in τ_d, …): no dataset carries an
H5MD ``unit`` attribute, which names physical units; each carries
``reduced_unit`` instead, and ``parameters/units`` says what the reduced
units are. ``parameters/conventions`` says which entry of ``stress`` the
``shear_stress`` observable holds (:func:`shear_stress_entry`; files without
it hold τ[x, y]). ``parameters/provenance`` holds the run's identity (a run
id and a hash of the scene), the checkpoints written and one record per
start or resume of the run (time, command line, host, device, versions).

Every time-dependent element has resizable, chunked datasets.

Writes are crash-safe: the file is changed only in *sessions*
(:func:`edit`), whose HDF5 writes go to memory; when a session ends, its
pages reach the file behind an undo journal (``<file>.journal``), after the
space they need has been reserved. A session that fails (a full disk, a
vanished folder) leaves the file byte for byte as it was; a process killed
while a session is committed leaves the journal, which :func:`recover`
(called by the runner under its lock) rolls back. The file is therefore
always the file as of the last complete session.
"""

from __future__ import annotations

import contextlib
import errno
import getpass
import io
import json
import os
import struct
import zlib

import h5py
import numpy as np

H5MD_VERSION = (1, 1)

#: groups of ``parameters/`` that are not part of the scene
NON_SCENE_GROUPS = ("versions", "engine", "units", "conventions", "provenance")

REDUCED_UNITS = {
    "length": "<R>, the sample mean bubble radius",
    "time": "tau_d = b <R> / F0",
    "force": "F0 = sigma <R>",
    "stress": "sigma / <R>",
    "energy": "sigma <R>^2",
    "note": "reduced units: the datasets carry no H5MD 'unit' attribute (which names physical units) "
            "but 'reduced_unit' in these units",
}

OBSERVABLE_UNITS = {
    "stress": "sigma/<R>", "stress_contact": "sigma/<R>", "stress_dissipative": "sigma/<R>",
    "stress_symmetric": "sigma/<R>", "shear_stress": "sigma/<R>", "n1": "sigma/<R>", "n2": "sigma/<R>",
    "pressure": "sigma/<R>", "viscosity": "sigma tau_d/<R>", "energy_per_bubble": "sigma <R>^2",
    "max_force": "sigma <R>", "dissipation_rate": "sigma <R>^2/tau_d", "strain": "1", "shear_rate": "1/tau_d",
}

#: the entry of ``stress`` that files without ``parameters/conventions`` hold in ``shear_stress``
LEGACY_SHEAR_STRESS_ENTRY = (0, 1)


def engine_shear_stress_entry() -> tuple[int, int]:
    """The entry (a, b) of the stress tensor that this engine's
    ``shear_stress`` and ``viscosity`` read."""
    from . import observables

    return tuple(int(v) for v in getattr(observables, "SHEAR_STRESS_ENTRY", LEGACY_SHEAR_STRESS_ENTRY))


def _convention_text(entry) -> tuple[str, str]:
    a, b = entry
    axes = "xyz"
    name = f"stress[{a}, {b}]"
    if (a, b) == (1, 0):
        return name, "traction tau[y,x]: the x force per area on a plane of normal y"
    return name, f"tau[{axes[a]},{axes[b]}]"


def shear_stress_entry(f) -> tuple[int, int]:
    """Which entry (a, b) of ``observables/stress`` a file's ``shear_stress``
    (and ``viscosity``) holds: ``parameters/conventions`` says so in files
    written since it exists; older files hold τ[x, y], i.e. (0, 1).

    ``f``: an open ``h5py.File`` or a path.
    """
    if not isinstance(f, (h5py.File, h5py.Group)):
        with h5py.File(f, "r") as opened:
            return shear_stress_entry(opened)
    for where in ("parameters/conventions", "observables/shear_stress"):
        if where in f:
            attrs = f[where].attrs
            key = "shear_stress_entry" if "shear_stress_entry" in attrs else "entry"
            if key in attrs:
                value = attrs[key]
                return int(value[0]), int(value[1])
    return LEGACY_SHEAR_STRESS_ENTRY


# --- crash-safe sessions ---------------------------------------------------

PAGE = 1 << 16
_JOURNAL_MAGIC = b"WFJOURN1"
_JOURNAL_END = b"WFJEND01"

# the system calls of a commit, through names that tests can replace to inject faults
_pwrite = os.pwrite
_fallocate = getattr(os, "posix_fallocate", None)


def _write_all(fd, data, offset):
    view = memoryview(data)
    while len(view):
        n = _pwrite(fd, view, offset)
        if n <= 0:
            raise OSError(errno.EIO, "short write")
        view, offset = view[n:], offset + n


class _Overlay(io.RawIOBase):
    """The file as HDF5 sees it during a session: the bytes on disk with every
    write kept in memory (pages of ``PAGE`` bytes) until :meth:`commit`.
    HDF5 reads and writes it through h5py's ``fileobj`` driver; nothing it
    does can fail for want of disk space."""

    def __init__(self, fd, base_size):
        super().__init__()
        self.fd, self.base = fd, base_size
        self.size = base_size
        self.zero_from = base_size  # bytes of the base at or past this read as zeros (after a truncate)
        self.pages = {}
        self.pos = 0

    def readable(self):
        return True

    def writable(self):
        return True

    def seekable(self):
        return True

    def seek(self, offset, whence=0):
        if whence == 0:
            self.pos = offset
        elif whence == 1:
            self.pos += offset
        else:
            self.pos = self.size + offset
        return self.pos

    def tell(self):
        return self.pos

    def _base_bytes(self, offset, length):
        """Bytes [offset, offset + length) of the file as it was, zeros past its end."""
        out = bytearray(length)
        end = min(offset + length, self.zero_from)
        if self.fd is not None and end > offset:
            data = os.pread(self.fd, end - offset, offset)
            out[:len(data)] = data
        return out

    def _page(self, index):
        page = self.pages.get(index)
        if page is None:
            page = self.pages[index] = self._base_bytes(index * PAGE, PAGE)
        return page

    def readinto(self, buffer):
        view = memoryview(buffer).cast("B")
        start = self.pos
        end = min(start + len(view), self.size)
        if end <= start:
            return 0
        at = start
        while at < end:
            index, offset = divmod(at, PAGE)
            take = min(PAGE - offset, end - at)
            page = self.pages.get(index)
            if page is not None:
                view[at - start:at - start + take] = page[offset:offset + take]
            else:
                # a run of pages not written: one read of the file
                run_end = at + take
                while run_end < end and (run_end // PAGE) not in self.pages:
                    run_end = min(end, (run_end // PAGE + 1) * PAGE)
                take = run_end - at
                view[at - start:at - start + take] = self._base_bytes(at, take)
            at += take
        self.pos = end
        return end - start

    def write(self, buffer):
        view = memoryview(buffer).cast("B")
        at, done, n = self.pos, 0, len(view)
        while done < n:
            index, offset = divmod(at + done, PAGE)
            take = min(PAGE - offset, n - done)
            self._page(index)[offset:offset + take] = view[done:done + take]
            done += take
        self.pos = at + n
        self.size = max(self.size, self.pos)
        return n

    def truncate(self, size=None):
        size = self.pos if size is None else int(size)
        if size < self.size:
            for index, page in self.pages.items():
                cut = size - index * PAGE
                if cut < PAGE:
                    page[max(cut, 0):] = bytes(PAGE - max(cut, 0))
            self.zero_from = min(self.zero_from, size)
        self.size = size
        return size

    def flush(self):
        pass

    def close(self):  # the descriptor belongs to the session
        super().close()

    # --- reaching the disk ------------------------------------------------

    def _dirty(self):
        """(offset, bytes) of every written page, clipped to the new size."""
        if self.zero_from < min(self.base, self.size):
            # truncated, then grown again: the file's old bytes there must become zeros
            for index in range(self.zero_from // PAGE, (min(self.base, self.size) - 1) // PAGE + 1):
                self._page(index)
        out = []
        for index in sorted(self.pages):
            offset = index * PAGE
            if offset >= self.size:
                continue
            out.append((offset, bytes(self.pages[index][:min(PAGE, self.size - offset)])))
        return out

    def commit_new(self, path):
        """Write the whole file to ``path`` through a temporary file and an
        atomic rename; a failure leaves ``path`` as it was."""
        tmp = path + ".tmp"
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            _reserve(fd, 0, self.size)
            for offset, data in self._dirty():
                _write_all(fd, data, offset)
            os.ftruncate(fd, self.size)
        except BaseException:
            os.close(fd)
            with contextlib.suppress(OSError):
                os.remove(tmp)
            raise
        os.close(fd)
        os.replace(tmp, path)

    def commit(self, path):
        """Bring the session's changes to the file in place, behind an undo
        journal; a failure rolls the file back to what it was. Only bytes that
        differ from the file's are journaled and written (HDF5 rewrites whole
        chunks; an append changes only their new rows)."""
        old, new = self.base, self.size
        undo, writes = [], []
        for offset, data in self._dirty():
            inside = max(0, min(len(data), old - offset))
            if inside:
                before = os.pread(self.fd, inside, offset)
                for start, end in _changed_runs(before, data[:inside]):
                    undo.append((offset + start, before[start:end]))
                    writes.append((offset + start, data[start:end]))
            if inside < len(data):
                writes.append((offset + inside, data[inside:]))
        if new < old:
            undo.append((new, os.pread(self.fd, old - new, new)))
        if not writes and new == old:
            return
        st = os.fstat(self.fd)
        journal = path + ".journal"
        _write_journal(journal, st.st_dev, st.st_ino, old, undo)
        try:
            if new > old:
                _reserve(self.fd, old, new - old)
            for offset, data in writes:
                _write_all(self.fd, data, offset)
            if new != os.fstat(self.fd).st_size:
                os.ftruncate(self.fd, new)
        except BaseException:
            _roll_back(self.fd, old, undo)
            with contextlib.suppress(OSError):
                os.remove(journal)
            raise
        os.remove(journal)  # the commit point


def _changed_runs(before: bytes, after: bytes, gap=256):
    """[start, end) ranges where two equal-length byte strings differ, runs
    closer than ``gap`` bytes merged."""
    a = np.frombuffer(before, dtype=np.uint8)
    b = np.frombuffer(after, dtype=np.uint8)
    changed = np.flatnonzero(a != b)
    if changed.size == 0:
        return []
    breaks = np.flatnonzero(np.diff(changed) > gap)
    starts = np.concatenate(([changed[0]], changed[breaks + 1]))
    ends = np.concatenate((changed[breaks], [changed[-1]])) + 1
    return list(zip(starts.tolist(), ends.tolist()))


def _reserve(fd, offset, length):
    """Allocate the space a write will need before anything is written, so
    that a full disk is found while the file is still intact."""
    if length <= 0 or _fallocate is None:
        return
    try:
        _fallocate(fd, offset, length)
    except OSError as err:
        if err.errno in (errno.EOPNOTSUPP, errno.EINVAL, errno.ENOSYS):
            return  # a file system without fallocate: the writes will tell
        raise


def _roll_back(fd, old_size, undo):
    # in-place writes of bytes that were there (they need no new space); if
    # they fail too, the journal stays for recover()
    for offset, data in reversed(undo):
        view = memoryview(data)
        while len(view):
            n = os.pwrite(fd, view, offset)
            view, offset = view[n:], offset + n
    os.ftruncate(fd, old_size)


def _write_journal(path, dev, ino, old_size, undo):
    parts = [_JOURNAL_MAGIC, struct.pack("<QQQQ", dev, ino, old_size, len(undo))]
    for offset, data in undo:
        parts.append(struct.pack("<QQ", offset, len(data)))
        parts.append(data)
    body = b"".join(parts)
    blob = body + _JOURNAL_END + struct.pack("<I", zlib.crc32(body))
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        _write_all(fd, blob, 0)
    except BaseException:
        os.close(fd)
        with contextlib.suppress(OSError):
            os.remove(path)
        raise
    os.close(fd)


class JournalError(ValueError):
    """A journal next to a file that does not belong to it."""


def recover(path) -> bool:
    """Roll ``path`` back to its last complete session if a session was cut
    short (its journal is still there). True if it rolled back. Call only
    while holding the run's lock."""
    journal = os.fspath(path) + ".journal"
    if not os.path.exists(journal):
        return False
    with open(journal, "rb") as fj:
        blob = fj.read()
    complete = (len(blob) >= len(_JOURNAL_MAGIC) + 32 + 12 and blob.startswith(_JOURNAL_MAGIC)
                and blob[-12:-4] == _JOURNAL_END
                and struct.unpack("<I", blob[-4:])[0] == zlib.crc32(blob[:-12]))
    if not complete:
        # cut short while being written: the file was not touched yet
        os.remove(journal)
        return False
    dev, ino, old_size, count = struct.unpack("<QQQQ", blob[8:40])
    if not os.path.exists(path):
        os.remove(journal)
        return False
    st = os.stat(path)
    if (st.st_dev, st.st_ino) != (dev, ino):
        raise JournalError(f"{journal}: the journal of an interrupted write does not belong to {path} "
                           f"(the file was replaced); remove one of them")
    undo, at = [], 40
    for _ in range(count):
        offset, length = struct.unpack("<QQ", blob[at:at + 16])
        undo.append((offset, blob[at + 16:at + 16 + length]))
        at += 16 + length
    fd = os.open(path, os.O_RDWR)
    try:
        _roll_back(fd, old_size, undo)
    finally:
        os.close(fd)
    os.remove(journal)
    return True


@contextlib.contextmanager
def edit(path):
    """An ``h5py.File`` open for writing whose changes reach ``path`` only
    when the block ends without an exception, all or nothing (OSError if the
    disk refuses them; the file is then as it was)."""
    path = os.fspath(path)
    fd = os.open(path, os.O_RDWR)
    try:
        overlay = _Overlay(fd, os.fstat(fd).st_size)
        f = h5py.File(overlay, "r+")
        try:
            yield f
        finally:
            f.close()
        overlay.commit(path)
    finally:
        os.close(fd)


@contextlib.contextmanager
def create(path):
    """A new ``h5py.File`` that appears at ``path`` (atomically replacing
    what was there) when the block ends without an exception."""
    overlay = _Overlay(None, 0)
    f = h5py.File(overlay, "w")
    try:
        yield f
    finally:
        f.close()
    overlay.commit_new(os.fspath(path))


# --- elements ---------------------------------------------------------------

def _create_element(group, name, sample_shape, dtype, *, unit=None, chunk_rows=None):
    element = group.create_group(name)
    sample_shape = tuple(sample_shape)
    rows = chunk_rows or max(1, min(1024, (1 << 18) // max(1, int(np.prod(sample_shape, dtype=np.int64)) * 8)))
    element.create_dataset("step", shape=(0,), maxshape=(None,), dtype=np.int64, chunks=(max(rows, 64),))
    time = element.create_dataset("time", shape=(0,), maxshape=(None,), dtype=np.float64, chunks=(max(rows, 64),))
    time.attrs["reduced_unit"] = "tau_d"
    value = element.create_dataset("value", shape=(0,) + sample_shape, maxshape=(None,) + sample_shape,
                                   dtype=dtype, chunks=(rows,) + sample_shape)
    if unit:
        value.attrs["reduced_unit"] = unit
    return element


def _crc(data, crc=0):
    return zlib.crc32(np.ascontiguousarray(data).view(np.uint8).reshape(-1), crc)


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


def _event_attrs(group, record: dict):
    for key, value in record.items():
        if isinstance(value, (list, tuple)):
            group.attrs[key] = np.array([str(v) for v in value], dtype=h5py.string_dtype())
        elif isinstance(value, dict):
            _event_attrs(group.create_group(key), value)
        else:
            group.attrs[key] = value


class H5MDWriter:
    """Writes one run's H5MD file.

    Args:
        path: the file, created anew (atomically replacing what was there;
            the caller decides about overwriting).
        n_bubbles: N.
        radii: (N,) radii, stored once.
        parameters: nested dict of the resolved scene (``Scene.to_dict()``).
        scene_toml: the same as TOML text.
        versions: e.g. {"warpfoam": "0.1.0", "warp": "1.19.0"}.
        engine: how the engine ran the scene, its execution plan
            (``ExecutionPlan.to_dict``: every "auto" decided, e.g.
            {"skin": 0.3, "lanes": 1, …}; ``parameters/engine``; not part of
            the scene).
        position_dtype: float32 or float64, as the engine computes.
        contact_numbers: whether trajectory frames carry contact numbers.
        provenance: {"run_id", "scene_sha256", "start": {...}}: the run's
            identity and the record of its start (``parameters/provenance``).

    Writes happen inside ``with writer:`` (one crash-safe session, see
    :func:`edit`). The writer keeps the row count and a CRC-32 of every
    time-dependent dataset (:meth:`lengths`, :attr:`crc`), which a
    checkpoint stores so that a resume can tell the file is the one it left.
    """

    def __init__(self, path, *, n_bubbles, radii, parameters, scene_toml, versions, position_dtype,
                 contact_numbers=False, engine=None, provenance=None):
        self.path = os.fspath(path)
        self.n = n_bubbles
        self.contact_numbers = contact_numbers
        self._file = None
        self._session = None
        with create(self.path) as f:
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
            radius = bubbles.create_dataset("radius", data=np.asarray(radii, dtype=np.float64))
            radius.attrs["reduced_unit"] = "<R>"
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
            units = params.create_group("units")
            for key, value in REDUCED_UNITS.items():
                units.attrs[key] = value
            conventions = params.create_group("conventions")
            entry = engine_shear_stress_entry()
            name, meaning = _convention_text(entry)
            conventions.attrs["shear_stress_entry"] = np.array(entry, dtype=np.int32)
            conventions.attrs["shear_stress"] = name
            conventions.attrs["shear_stress_convention"] = meaning
            conventions.attrs["viscosity"] = f"-{name} / shear_rate"
            conventions.attrs["stress_sign"] = "pressure-tensor sign: tau[a,b] = sum (r_ij)_a (F_ij)_b / V"
            prov = params.create_group("provenance")
            provenance = dict(provenance or {})
            start = provenance.pop("start", None)
            for key, value in provenance.items():
                prov.attrs[key] = value
            prov.create_dataset("checkpoint_step", shape=(0,), maxshape=(None,), dtype=np.int64, chunks=(256,))
            prov.create_group("events")
            if start is not None:
                _event_attrs(prov["events"].create_group("0"), start)
            self._lengths = element_lengths(f)
            self.crc = {name: 0 for name in _crc_names(self._lengths)}
            self.crc["particles/bubbles/radius"] = _crc(radius[()])

    @classmethod
    def reopen(cls, path, *, contact_numbers=False, crc=None):
        """A writer that appends to an existing file (after :func:`trim`);
        ``crc``: the CRCs of its rows (from the checkpoint, verified)."""
        writer = cls.__new__(cls)
        writer.path = os.fspath(path)
        writer.contact_numbers = contact_numbers
        writer._file = None
        writer._session = None
        with h5py.File(writer.path, "r") as f:
            writer.n = int(f["particles/bubbles/radius"].shape[0])
            writer._lengths = element_lengths(f)
            writer.crc = dict(crc) if crc is not None else file_crc(f, writer._lengths)
        return writer

    # the file is changed only in sessions, so that between them it is closed
    # and consistent on disk whatever happens to the process
    def __enter__(self):
        self._session = edit(self.path)
        self._file = self._session.__enter__()
        self._saved = (dict(self._lengths), dict(self.crc))
        return self

    def __exit__(self, *exc):
        session, self._session, self._file = self._session, None, None
        try:
            session.__exit__(*exc)
        except BaseException:
            self._lengths, self.crc = self._saved  # nothing reached the file
            raise
        if exc[0] is not None:
            self._lengths, self.crc = self._saved
        return False

    def _append(self, name, element, steps, times, values):
        """Append rows (one resize per dataset, whatever the number of rows)."""
        n, m = element["step"].shape[0], len(steps)
        if m == 0:
            return
        columns = {"step": np.asarray(steps, dtype=np.int64), "time": np.asarray(times, dtype=np.float64),
                   "value": np.ascontiguousarray(values, dtype=element["value"].dtype)}
        for ds, data in columns.items():
            element[ds].resize(n + m, axis=0)
            element[ds][n:] = data
            key = f"{name}/{ds}"
            self.crc[key] = _crc(data, self.crc.get(key, 0))
        self._lengths[name] = n + m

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
                element = _create_element(obs, name, values.shape[1:], dtype, unit=OBSERVABLE_UNITS.get(name))
                if name in ("shear_stress", "viscosity"):
                    entry_name, meaning = _convention_text(engine_shear_stress_entry())
                    element.attrs["entry"] = entry_name
                    element.attrs["convention"] = meaning
            self._append(f"observables/{name}", obs[name], steps, times, values)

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
        base = "particles/bubbles"
        self._append(f"{base}/box/edges", bubbles["box/edges"], steps, times, edges)
        self._append(f"{base}/box/lees_edwards_offset", bubbles["box/lees_edwards_offset"], steps, times,
                     np.array([fr["offset"] for fr in frames]))
        self._append(f"{base}/position", bubbles["position"], steps, times,
                     np.stack([fr["positions"] for fr in frames]))
        if self.contact_numbers:
            self._append(f"{base}/contact_number", bubbles["contact_number"], steps, times,
                         np.stack([fr["contact_number"] for fr in frames]))

    def add_checkpoint(self, step):
        """Record (in this session) that a checkpoint at ``step`` follows."""
        ds = self._file["parameters/provenance/checkpoint_step"]
        ds.resize(ds.shape[0] + 1, axis=0)
        ds[-1] = int(step)

    def add_event(self, record: dict):
        """Append a provenance record (start, resume, end of the run)."""
        events = self._file["parameters/provenance"].require_group("events")
        _event_attrs(events.create_group(str(len(events))), record)

    def lengths(self) -> dict:
        """Rows in every time-dependent element, by path."""
        return dict(self._lengths)


def element_lengths(f) -> dict:
    out = {}

    def visit(name, obj):
        if isinstance(obj, h5py.Group) and "step" in obj and "value" in obj:
            out[name] = int(obj["step"].shape[0])

    f.visititems(visit)
    return out


def _crc_names(lengths):
    return [f"{name}/{ds}" for name in lengths for ds in ("step", "time", "value")]


def file_crc(f, lengths: dict, rows_per_read=None) -> dict:
    """CRC-32 of the first ``lengths[name]`` rows of every element's datasets
    (and of ``particles/bubbles/radius``), read back from the file: every
    byte that a resume keeps is read once."""
    out = {}
    for name, n in lengths.items():
        for ds_name in ("step", "time", "value"):
            ds = f[name][ds_name]
            row_bytes = max(1, int(np.prod(ds.shape[1:], dtype=np.int64)) * ds.dtype.itemsize)
            block = rows_per_read or max(1, (1 << 26) // row_bytes)
            crc = 0
            for start in range(0, n, block):
                crc = _crc(ds[start:min(n, start + block)], crc)
            out[f"{name}/{ds_name}"] = crc
    out["particles/bubbles/radius"] = _crc(f["particles/bubbles/radius"][()])
    return out


def trim(path, lengths: dict, *, checkpoint_step=None, event=None, provenance=None):
    """Cut every time-dependent element back to ``lengths[path]`` rows (0 for
    elements created after those lengths were taken) in one session; with
    ``checkpoint_step``, forget checkpoints recorded after it; ``event``: a
    provenance record to append in the same session; ``provenance``: the
    identity ({"run_id", "scene_sha256"}) to give a file written before
    ``parameters/provenance`` existed."""
    with edit(path) as f:
        if provenance is not None and "parameters/provenance" not in f:
            prov = f["parameters"].create_group("provenance")
            for key, value in provenance.items():
                prov.attrs[key] = value
            prov.create_dataset("checkpoint_step", data=np.array([checkpoint_step], dtype=np.int64),
                                maxshape=(None,), chunks=(256,))
            prov.create_group("events")
        for name, n in element_lengths(f).items():
            keep = lengths.get(name, 0)
            if keep < n:
                for ds in ("step", "time", "value"):
                    f[name][ds].resize(keep, axis=0)
            if keep == 0 and name.startswith("observables/") and name not in lengths:
                del f[name]
        steps = f.get("parameters/provenance/checkpoint_step")
        if checkpoint_step is not None and steps is not None:
            kept = steps[()]
            kept = kept[kept <= checkpoint_step]
            steps.resize(len(kept), axis=0)
            steps[:] = kept
        if event is not None and "parameters/provenance" in f:
            events = f["parameters/provenance"].require_group("events")
            _event_attrs(events.create_group(str(len(events))), event)


def read_parameters(path) -> dict:
    """The scene stored in ``parameters/`` back as plain data (``path``: a
    file name or an open ``h5py.File``)."""
    if isinstance(path, (h5py.File, h5py.Group)):
        return _read_attrs_tree(path["parameters"])
    with h5py.File(path, "r") as f:
        return _read_attrs_tree(f["parameters"])


def read_provenance(f) -> dict:
    """``parameters/provenance`` as plain data: the run's identity, the
    checkpoint steps and the list of events ({} for files without it)."""
    if "parameters/provenance" not in f:
        return {}
    group = f["parameters/provenance"]
    out = {key: _attr_value(value) for key, value in group.attrs.items()}
    out["checkpoint_step"] = [int(s) for s in group["checkpoint_step"][()]] if "checkpoint_step" in group else []
    events = group.get("events")
    out["events"] = ([_read_attrs_tree(events[k], skip=()) for k in sorted(events, key=int)]
                     if events is not None else [])
    return out


def _attr_value(v):
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.ndarray):
        return [_attr_value(x) for x in v.tolist()]
    if isinstance(v, np.generic):
        return v.item()
    return v


def _read_attrs_tree(group, skip=NON_SCENE_GROUPS) -> dict:
    out = {}
    for key, value in group.attrs.items():
        out[key] = _attr_value(value)
    for key, item in group.items():
        if isinstance(item, h5py.Group) and key not in skip:
            out[key] = _read_attrs_tree(item, skip)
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
        prov = read_provenance(f)
        events = prov.get("events", [])
        if events:
            start = events[0]
            resumes = [e for e in events if e.get("kind") == "resume"]
            devices = sorted({str(e.get("device")) for e in events if e.get("device")})
            ends = [e for e in events if e.get("kind") not in ("start", "resume", "equilibrated")]
            lines.append(f"run: started {start.get('time', '?')} on {start.get('host', '?')}, "
                         f"device {', '.join(devices) or '?'}; {len(resumes)} resume(s); "
                         f"{len(prov.get('checkpoint_step', []))} checkpoint(s)"
                         + (f"; last: {ends[-1].get('kind')} at step {ends[-1].get('step')}" if ends else ""))
        for e in events:
            if e.get("kind") == "equilibrated":
                lines.append(f"equilibration (stage {e.get('stage')}): {e.get('status')} after {e.get('steps')} "
                             f"steps, max|F| = {float(e.get('max_force', float('nan'))):.3g} over the last window "
                             f"(tolerance {float(e.get('tolerance', float('nan'))):g}, relaxation step "
                             f"{float(e.get('time_step', float('nan'))):g})")
        engine = dict(f["parameters/engine"].attrs) if "parameters/engine" in f else {}
        if "lanes" in engine:  # the execution plan (files from before it hold the skin alone)
            shown = ("device", "precision", "lanes", "skin", "list_build", "list_rebuilds", "system_blocks", "graphs")
            lines.append("engine: " + ", ".join(f"{k} {_attr_value(engine[k])}" for k in shown if k in engine))
        elif "skin" in engine:
            lines.append(f"engine: skin {float(engine['skin']):g}")
        name, meaning = _convention_text(shear_stress_entry(f))
        marked = "parameters/conventions" in f
        lines.append(f"shear_stress: {name}, {meaning}"
                     + ("" if marked else " (a file without parameters/conventions: the convention before it)"))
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
