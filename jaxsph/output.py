"""HDF5 output of a simulation (NumPy + h5py only; this module never imports jax).

File layout
-----------
Root attributes:

* ``jaxsph_version`` (str), ``dim`` (int), ``config`` (the resolved scene as
  TOML text), plus any extra ``attrs`` passed to :class:`FrameWriter`.

Datasets (``F`` frames, ``N`` particles, ``d`` = dim):

* ``time`` (F,) float64 and ``step`` (F,) int64
* ``position`` (F, N, d), ``velocity`` (F, N, d), ``density`` (F, N),
  ``pressure`` (F, N), ``energy`` (F, N) (only when ``energy=True``)
* one dataset per extra field, ``name`` -> (F, N, *trailing_shape)
* ``mass`` (N,) and ``kind`` (N,) int8, 0 = fluid (written once)

The per-frame datasets (and ``time``/``step``) are resizable along axis 0
(``maxshape[0] is None``).  Particle frame datasets are chunked one frame per
chunk and compressed (gzip level 4 + shuffle by default); their dtype is the
dtype of the arrays given to the first :meth:`FrameWriter.append` (float32 and
float64 are kept as they are), which is why they are created on the first
append rather than in the constructor.  ``time`` and ``step`` are tiny, so they
use uncompressed 1024-entry chunks instead.

Crash safety: every append writes the particle data first and the ``time`` and
``step`` entries last, then flushes the file, so a process killed between
appends leaves a file that opens and holds every completed frame.
``len(time)`` is the number of complete frames; :func:`read` and
:func:`read_frame` ignore any trailing partial frame in the other datasets.

XDMF sidecar
------------
Next to ``run.h5`` a ``run.xdmf`` (XDMF 3) is kept up to date for ParaView /
VisIt: a Temporal collection with one Uniform grid per frame, Polyvertex
topology, geometry and attributes read from the ``.h5`` (referenced by its
*relative* file name, so the pair can be moved together) through HyperSlab
DataItems selecting frame ``f``.  Attributes: ``velocity`` (Vector; Scalar in 1D),
``density``, ``pressure``, ``energy`` (Scalar), extra fields (Scalar for
per-particle scalars, Vector for 1-D trailing shapes; others are omitted) and
the static ``mass`` and ``kind``.  The sidecar is regenerated after every
append (written to a temporary file, then atomically renamed), so it is valid
after an interruption.

Geometry per dimension: 3D uses ``XYZ`` and 2D ``XY`` (ParaView sets z = 0).
XDMF cannot pad an HDF5 array with zeros, and we keep the HDF5 layout free of
viewer-only datasets, so 1D uses ``X_Y`` with *both* X and Y taken from the
same hyperslab of ``position[f, :, 0]``: the particles appear on the diagonal
``y = x``.  The X coordinate (and every attribute) is exact; use ParaView's
"Plot Data" / "Plot Over Line" or project with a Calculator (``coordsX*iHat``)
to get a horizontal line.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any, Mapping
from xml.sax.saxutils import quoteattr, escape

import h5py
import numpy as np

__all__ = ["OutputExistsError", "FrameWriter", "read", "read_frame", "read_checkpoint"]

_GZIP_LEVEL = 4
_SCALAR_CHUNK = 1024
_BASE_FIELDS = ("position", "velocity", "density", "pressure")
_RESERVED_NAMES = frozenset(
    {"time", "step", "position", "velocity", "density", "pressure", "energy", "mass", "kind"}
)
_RESERVED_ATTRS = frozenset({"jaxsph_version", "dim", "config"})


class OutputExistsError(Exception):
    """Raised when the output file exists and ``overwrite`` was not requested."""

    def __init__(self, path: os.PathLike | str):
        self.path = os.fspath(path)
        super().__init__(
            f"output file {self.path!r} already exists; pass --overwrite "
            f"(overwrite=True) to replace it"
        )


def _sidecar_path(path: Path) -> Path:
    return path.with_suffix(".xdmf")


def _xdmf_number_type(dtype: np.dtype) -> tuple[str, int]:
    dtype = np.dtype(dtype)
    if dtype.kind == "f":
        kind = "Float"
    elif dtype.kind == "i":
        kind = "Char" if dtype.itemsize == 1 else "Int"
    elif dtype.kind == "u":
        kind = "UChar" if dtype.itemsize == 1 else "UInt"
    elif dtype.kind == "b":
        kind = "UChar"
    else:
        raise TypeError(f"dtype {dtype} cannot be described in XDMF")
    return kind, dtype.itemsize


class FrameWriter:
    """Write simulation frames to an HDF5 file (plus an XDMF sidecar).

    Parameters
    ----------
    path : output ``.h5`` path.  The sidecar is ``path`` with suffix ``.xdmf``.
    dim, n : spatial dimension (1, 2 or 3) and number of particles.
    config_toml : the resolved scene as TOML text (root attribute ``config``).
    mass : (n,) particle masses (or a scalar, broadcast); dtype kept if float.
    kind : (n,) particle kinds (or a scalar), stored as int8, 0 = fluid.
    energy : whether an ``energy`` dataset is written (then ``append`` needs it).
    version : jaxsph version string (root attribute ``jaxsph_version``).
    overwrite : replace an existing file instead of raising
        :class:`OutputExistsError`.
    extra_fields : ``{name: trailing_shape}``, e.g. ``{"h": ()}`` gives a
        dataset ``h`` of shape (F, n).  ``append`` must then receive ``h=...``.
    compression : h5py compression filter for the frame datasets (``"gzip"``
        uses level 4; shuffle is enabled whenever compression is), or ``None``.
    attrs : extra root attributes (must not reuse the reserved names).
    """

    def __init__(
        self,
        path,
        *,
        dim: int,
        n: int,
        config_toml: str,
        mass,
        kind,
        energy: bool,
        version: str,
        overwrite: bool = False,
        extra_fields: dict[str, tuple] | None = None,
        compression="gzip",
        attrs: dict | None = None,
    ):
        self._file: h5py.File | None = None
        self._closed = True
        self.path = Path(os.fspath(path))
        self.xdmf_path = _sidecar_path(self.path)
        if self.xdmf_path == self.path:
            raise ValueError(f"output path {str(self.path)!r} must not end in .xdmf")

        if int(dim) != dim or dim not in (1, 2, 3):
            raise ValueError(f"dim must be 1, 2 or 3, got {dim!r}")
        if int(n) != n or n < 1:
            raise ValueError(f"n must be a positive integer, got {n!r}")
        self.dim = int(dim)
        self.n = int(n)
        self.energy = bool(energy)
        if not isinstance(config_toml, str):
            raise TypeError("config_toml must be a str (TOML text)")
        if not isinstance(version, str):
            raise TypeError("version must be a str")

        # --- extra fields -------------------------------------------------
        self.extra_fields: dict[str, tuple[int, ...]] = {}
        for name, shape in (extra_fields or {}).items():
            if not isinstance(name, str) or not name or "/" in name or name.startswith("."):
                raise ValueError(f"invalid extra field name {name!r}")
            if name in _RESERVED_NAMES:
                raise ValueError(f"extra field name {name!r} clashes with a built-in dataset")
            if isinstance(shape, (int, np.integer)):
                shape = (int(shape),)
            shape = tuple(int(s) for s in shape)
            if any(s < 1 for s in shape):
                raise ValueError(f"extra field {name!r} has invalid trailing shape {shape}")
            self.extra_fields[name] = shape

        # --- static per-particle arrays ----------------------------------
        mass_arr = np.asarray(mass)
        if mass_arr.ndim == 0:
            mass_arr = np.full(self.n, mass_arr)
        if mass_arr.shape != (self.n,):
            raise ValueError(f"mass must have shape ({self.n},), got {mass_arr.shape}")
        if mass_arr.dtype.kind != "f":
            mass_arr = mass_arr.astype(np.float64)
        kind_arr = np.asarray(kind)
        if kind_arr.ndim == 0:
            kind_arr = np.full(self.n, kind_arr)
        if kind_arr.shape != (self.n,):
            raise ValueError(f"kind must have shape ({self.n},), got {kind_arr.shape}")
        if kind_arr.dtype.kind not in "iub" and not np.array_equal(kind_arr, np.round(kind_arr)):
            raise ValueError("kind must hold integer codes")
        if kind_arr.size and (kind_arr.min() < -128 or kind_arr.max() > 127):
            raise ValueError("kind codes must fit in int8")
        kind_arr = kind_arr.astype(np.int8)

        # --- user attributes ----------------------------------------------
        user_attrs = dict(attrs or {})
        clash = _RESERVED_ATTRS.intersection(user_attrs)
        if clash:
            raise ValueError(f"attrs may not set reserved attribute(s) {sorted(clash)}")
        for key, value in user_attrs.items():
            if value is None:
                raise TypeError(f"attribute {key!r} is None, which HDF5 cannot store")

        if compression is None:
            self._comp: dict[str, Any] = {}
        elif compression == "gzip":
            self._comp = {"compression": "gzip", "compression_opts": _GZIP_LEVEL, "shuffle": True}
        else:
            self._comp = {"compression": compression, "shuffle": True}

        # --- create the file ------------------------------------------------
        # the .xdmf sidecar is derived from the .h5 and always rewritten
        if not overwrite and self.path.exists():
            raise OutputExistsError(self.path)
        parent = self.path.parent
        if not parent.is_dir():
            raise OSError(
                f"cannot create output file {str(self.path)!r}: directory "
                f"{str(parent)!r} does not exist or is not a directory"
            )
        try:
            f = h5py.File(self.path, "w")
        except OSError as exc:
            raise OSError(
                f"cannot create output file {str(self.path)!r} (is the directory "
                f"writable?): {exc}"
            ) from exc
        self._file = f
        self._closed = False
        try:
            f.attrs["jaxsph_version"] = version
            f.attrs["dim"] = np.int64(self.dim)
            f.attrs["config"] = config_toml
            for key, value in user_attrs.items():
                f.attrs[key] = value
            f.create_dataset("mass", data=mass_arr)
            f.create_dataset("kind", data=kind_arr)
            for name, dtype in (("time", np.float64), ("step", np.int64)):
                f.create_dataset(name, shape=(0,), maxshape=(None,), dtype=dtype,
                                 chunks=(_SCALAR_CHUNK,))
            f.flush()
            self._n_frames = 0
            self._write_xdmf()
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------
    @property
    def n_frames(self) -> int:
        """Number of complete frames written so far."""
        return self._n_frames

    @property
    def closed(self) -> bool:
        return self._closed

    def _frame_names(self) -> list[str]:
        names = list(_BASE_FIELDS)
        if self.energy:
            names.append("energy")
        names.extend(self.extra_fields)
        return names

    def _trailing(self, name: str) -> tuple[int, ...]:
        if name in ("position", "velocity"):
            return (self.dim,)
        if name in ("density", "pressure", "energy"):
            return ()
        return self.extra_fields[name]

    def append(self, *, time: float, step: int, position, velocity, density, pressure,
               energy=None, **extra) -> None:
        """Append one frame; the file is flushed before returning."""
        if self._closed:
            raise ValueError(f"FrameWriter for {str(self.path)!r} is closed")
        unknown = set(extra) - set(self.extra_fields)
        if unknown:
            raise TypeError(f"unexpected extra field(s) {sorted(unknown)}; declare them "
                            f"in extra_fields")
        missing = set(self.extra_fields) - set(extra)
        if missing:
            raise ValueError(f"missing extra field(s) {sorted(missing)}")
        if self.energy and energy is None:
            raise ValueError("energy=True: append() needs an energy array")
        if not self.energy and energy is not None:
            raise ValueError("energy=False: this file has no energy dataset")

        step_arr = np.asarray(step)
        if step_arr.ndim != 0 or step_arr.dtype.kind not in "iu":
            raise TypeError(f"step must be an integer scalar, got {step!r}")
        time_arr = np.asarray(time)
        if time_arr.ndim != 0 or time_arr.dtype.kind not in "iuf":
            raise TypeError(f"time must be a real scalar, got {time!r}")

        values = {"position": position, "velocity": velocity, "density": density,
                  "pressure": pressure}
        if self.energy:
            values["energy"] = energy
        values.update(extra)
        arrays: dict[str, np.ndarray] = {}
        for name in self._frame_names():
            arr = np.asarray(values[name])
            expected = (self.n,) + self._trailing(name)
            if arr.shape != expected:
                raise ValueError(f"{name} must have shape {expected}, got {arr.shape}")
            if arr.dtype.kind not in "biuf":
                raise TypeError(f"{name} has unsupported dtype {arr.dtype}")
            arrays[name] = arr

        f = self._file
        i = self._n_frames
        # Frame data first ...
        for name, arr in arrays.items():
            if name not in f:
                shape = (0,) + arr.shape
                f.create_dataset(name, shape=shape, maxshape=(None,) + arr.shape,
                                 dtype=arr.dtype, chunks=(1,) + arr.shape, **self._comp)
            ds = f[name]
            ds.resize(i + 1, axis=0)
            ds[i] = arr
        # ... then time/step, so a reader never sees a time without its data.
        for name, val in (("time", time_arr.astype(np.float64)),
                          ("step", step_arr.astype(np.int64))):
            ds = f[name]
            ds.resize(i + 1, axis=0)
            ds[i] = val
        f.flush()
        self._n_frames = i + 1
        self._write_xdmf()

    # ------------------------------------------------------------------
    @classmethod
    def reopen(cls, path, config_toml: str | None = None) -> "FrameWriter":
        """Open an existing output file to append frames (``--resume``).

        Any trailing partial frame (data written, ``time`` not) is dropped, so the file
        holds exactly ``len(time)`` frames before the next :meth:`append`.
        ``config_toml`` replaces the ``config`` attribute (a resume that runs further
        than the first run: the file then describes the run it holds).
        """
        self = cls.__new__(cls)
        self._file = None
        self._closed = True
        self.path = Path(os.fspath(path))
        self.xdmf_path = _sidecar_path(self.path)
        f = h5py.File(self.path, "r+")
        try:
            self.dim = int(f.attrs["dim"])
            self.n = int(f["mass"].shape[0])
            nf = int(f["time"].shape[0])
            names = _frame_dataset_names(f)
            self.energy = "energy" in names
            self.extra_fields = {k: tuple(f[k].shape[2:]) for k in names
                                 if k not in _RESERVED_NAMES}
            comp = f["position"].compression if "position" in f else None
            self._comp = {} if comp is None else {
                "compression": comp, "compression_opts": f["position"].compression_opts,
                "shuffle": f["position"].shuffle}
            for k in names:
                if f[k].shape[0] > nf:
                    f[k].resize(nf, axis=0)
            if f["step"].shape[0] > nf:
                f["step"].resize(nf, axis=0)
            if config_toml is not None:
                f.attrs["config"] = config_toml
        except BaseException:
            f.close()
            raise
        self._file, self._closed, self._n_frames = f, False, nf
        return self

    def write_checkpoint(self, step: int, arrays: Mapping[str, np.ndarray],
                         attrs: Mapping[str, Any]) -> None:
        """Store what a resume from the frame about to be appended needs.

        Two slots (``checkpoint/0`` and ``checkpoint/1``) alternate, each with its
        ``step`` attribute written last: the next :meth:`append` flushes the new slot
        with its frame, and until then the other slot still matches the last complete
        frame, so a process killed between the two leaves a consistent pair.  Datasets
        are contiguous and overwritten in place (no file growth per frame).
        """
        f = self._file
        root = f.require_group("checkpoint")
        last = int(f["step"][self._n_frames - 1]) if self._n_frames else None
        slot = "0"
        if "0" in root and root["0"].attrs.get("step", -1) == last:
            slot = "1"
        g = root.require_group(slot)
        if "step" in g.attrs:
            del g.attrs["step"]
        for name in list(g):
            if name not in arrays:
                del g[name]
        for name, arr in arrays.items():
            arr = np.asarray(arr)
            if name in g and (g[name].shape != arr.shape or g[name].dtype != arr.dtype):
                del g[name]
            if name in g:
                g[name][...] = arr
            else:
                g.create_dataset(name, data=arr)
        for k, v in attrs.items():
            g.attrs[k] = v
        g.attrs["step"] = np.int64(step)

    # ------------------------------------------------------------------
    def _write_xdmf(self) -> None:
        text = self._xdmf_text()
        directory = self.xdmf_path.parent
        fd, tmp = tempfile.mkstemp(prefix="." + self.xdmf_path.name + ".",
                                   suffix=".tmp", dir=directory)
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                fh.write(text)
            os.chmod(tmp, 0o644)
            os.replace(tmp, self.xdmf_path)
        except BaseException:
            try:
                os.unlink(tmp)
            except OSError:
                pass
            raise

    def _xdmf_text(self) -> str:
        f = self._file
        nf, n, d = self._n_frames, self.n, self.dim
        h5name = self.path.name
        times = f["time"][:nf]

        def src(name: str) -> tuple[str, tuple[int, ...]]:
            ds = f[name]
            shape = (nf,) + ds.shape[1:]
            ntype, prec = _xdmf_number_type(ds.dtype)
            item = (f'<DataItem Dimensions="{" ".join(map(str, shape))}" NumberType="{ntype}" '
                    f'Precision="{prec}" Format="HDF">{escape(h5name)}:/{escape(name)}</DataItem>')
            return item, shape

        def slab(name: str, frame: int, component: int | None = None) -> str:
            item, shape = src(name)
            rank = len(shape)
            start = [frame] + [0] * (rank - 1)
            count = [1] + list(shape[1:])
            if component is not None:
                start[-1] = component
                count[-1] = 1
            stride = [1] * rank
            out_dims = [n] if component is not None else list(shape[1:])
            return (
                f'<DataItem ItemType="HyperSlab" Dimensions="{" ".join(map(str, out_dims))}" '
                f'Type="HyperSlab">'
                f'<DataItem Dimensions="3 {rank}" NumberType="Int" Format="XML">'
                f'{" ".join(map(str, start))} {" ".join(map(str, stride))} '
                f'{" ".join(map(str, count))}</DataItem>{item}</DataItem>'
            )

        def static(name: str) -> str:
            ds = f[name]
            ntype, prec = _xdmf_number_type(ds.dtype)
            return (f'<DataItem Dimensions="{n}" NumberType="{ntype}" Precision="{prec}" '
                    f'Format="HDF">{escape(h5name)}:/{name}</DataItem>')

        attr_fields: list[tuple[str, str]] = [("velocity", "Vector"), ("density", "Scalar"),
                                              ("pressure", "Scalar")]
        if self.energy:
            attr_fields.append(("energy", "Scalar"))
        for name, shape in self.extra_fields.items():
            if shape == ():
                attr_fields.append((name, "Scalar"))
            elif len(shape) == 1:
                attr_fields.append((name, "Vector"))

        lines = [
            '<?xml version="1.0" encoding="utf-8"?>',
            '<!DOCTYPE Xdmf SYSTEM "Xdmf.dtd" []>',
            '<Xdmf Version="3.0" xmlns:xi="http://www.w3.org/2001/XInclude">',
            "  <Domain>",
            '    <Grid Name="frames" GridType="Collection" CollectionType="Temporal">',
        ]
        for fr in range(nf):
            lines.append(f'      <Grid Name="frame_{fr:06d}" GridType="Uniform">')
            lines.append(f'        <Time Value={quoteattr(repr(float(times[fr])))}/>')
            lines.append(f'        <Topology TopologyType="Polyvertex" NumberOfElements="{n}" '
                         f'NodesPerElement="1"/>')
            if d == 3:
                lines.append(f'        <Geometry GeometryType="XYZ">{slab("position", fr)}'
                             f'</Geometry>')
            elif d == 2:
                lines.append(f'        <Geometry GeometryType="XY">{slab("position", fr)}'
                             f'</Geometry>')
            else:  # 1D: X and Y both from x (see module docstring)
                x = slab("position", fr, component=0)
                lines.append(f'        <Geometry GeometryType="X_Y">{x}{x}</Geometry>')
            for name, atype in attr_fields:
                if atype == "Vector" and f[name].shape[2:] == (1,):
                    # a 1-component "vector" (1D velocity) is written as a Scalar
                    lines.append(f'        <Attribute Name={quoteattr(name)} AttributeType='
                                 f'"Scalar" Center="Node">{slab(name, fr, component=0)}'
                                 f'</Attribute>')
                    continue
                lines.append(f'        <Attribute Name={quoteattr(name)} AttributeType="{atype}" '
                             f'Center="Node">{slab(name, fr)}</Attribute>')
            for name in ("mass", "kind"):
                lines.append(f'        <Attribute Name="{name}" AttributeType="Scalar" '
                             f'Center="Node">{static(name)}</Attribute>')
            lines.append("      </Grid>")
        lines += ["    </Grid>", "  </Domain>", "</Xdmf>", ""]
        return "\n".join(lines)

    # ------------------------------------------------------------------
    def close(self) -> None:
        """Flush and close the file.  Calling it again does nothing."""
        if self._closed:
            return
        self._closed = True
        f, self._file = self._file, None
        if f is not None:
            try:
                f.flush()
            finally:
                f.close()

    def __enter__(self) -> "FrameWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else f"{self._n_frames} frames"
        return f"FrameWriter({str(self.path)!r}, dim={self.dim}, n={self.n}, {state})"


# ----------------------------------------------------------------------
# Reading
# ----------------------------------------------------------------------
def _attr_value(value):
    if isinstance(value, bytes):
        return value.decode("utf-8")
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.copy()
    return value


def _read_attrs(f: h5py.File) -> dict:
    return {key: _attr_value(val) for key, val in f.attrs.items()}


def _frame_dataset_names(f: h5py.File) -> list[str]:
    return [name for name, obj in f.items()
            if isinstance(obj, h5py.Dataset) and name not in ("time", "step", "mass", "kind")
            and obj.maxshape and obj.maxshape[0] is None]


def read(path) -> dict:
    """Read a whole output file.

    Returns a dict with a NumPy array per dataset (frame datasets limited to
    the ``len(time)`` complete frames) and ``"attrs"``: the root attributes.
    """
    with h5py.File(os.fspath(path), "r") as f:
        nf = f["time"].shape[0]
        frame_names = set(_frame_dataset_names(f)) | {"time", "step"}
        out: dict[str, Any] = {}
        for name, obj in f.items():
            if not isinstance(obj, h5py.Dataset):
                continue
            if name in frame_names:
                out[name] = obj[:nf]
            else:
                out[name] = obj[()]
        out["attrs"] = _read_attrs(f)
    return out


def read_checkpoint(path) -> dict:
    """The checkpoint of the last complete frame: ``{'step', 'time', 'frames',
    'arrays': {name: array}, 'attrs': {...}}``.  ``ValueError`` if there is none."""
    with h5py.File(os.fspath(path), "r") as f:
        nf = f["time"].shape[0]
        if nf == 0:
            raise ValueError("the file holds no complete frame")
        step = int(f["step"][nf - 1])
        for g in f.get("checkpoint", {}).values():
            if g.attrs.get("step", None) == step:
                return {"step": step, "time": float(f["time"][nf - 1]), "frames": nf,
                        "arrays": {k: g[k][()] for k in g},
                        "attrs": {k: _attr_value(v) for k, v in g.attrs.items()}}
    raise ValueError(f"no checkpoint for the last frame (step {step}); the file was not "
                     f"written by 'jaxsph run', or by an older version")


def read_frame(path, index: int = -1) -> dict:
    """Read one frame: its fields plus ``time`` (float), ``step`` (int),
    and the static ``mass`` and ``kind`` arrays.  ``index`` may be negative."""
    if isinstance(index, bool) or not isinstance(index, (int, np.integer)):
        raise TypeError(f"frame index {index!r}: give an int (read_frame(path, 1.7) read "
                        f"frame 1); the frame nearest a time t is "
                        f"numpy.argmin(abs(read(path)['time'] - t))")
    with h5py.File(os.fspath(path), "r") as f:
        nf = f["time"].shape[0]
        i = int(index)
        if i < 0:
            i += nf
        if not 0 <= i < nf:
            raise IndexError(f"frame index {index} out of range for {nf} frame(s) in "
                             f"{os.fspath(path)!r}")
        out: dict[str, Any] = {"time": float(f["time"][i]), "step": int(f["step"][i])}
        for name in _frame_dataset_names(f):
            out[name] = f[name][i]
        out["mass"] = f["mass"][()]
        out["kind"] = f["kind"][()]
    return out
