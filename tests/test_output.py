"""Tests for jaxsph.output (HDF5 frames + XDMF sidecar)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET
from pathlib import Path

import h5py
import numpy as np
import pytest

from jaxsph.output import FrameWriter, OutputExistsError, read, read_frame

REPO_ROOT = Path(__file__).resolve().parents[1]
CONFIG = '[scene]\nname = "dam break"\ndim = 2\n'
FRAME_FIELDS = ("position", "velocity", "density", "pressure")


def make_frames(n, dim, nframes, dtype, *, energy=False, extra=None, seed=0):
    rng = np.random.default_rng(seed)
    frames = []
    for f in range(nframes):
        fr = {
            "time": 0.125 * f + 0.1,
            "step": 10 * f + 3,
            "position": rng.random((n, dim)).astype(dtype),
            "velocity": rng.standard_normal((n, dim)).astype(dtype),
            "density": (1000 + rng.random(n)).astype(dtype),
            "pressure": rng.standard_normal(n).astype(dtype),
        }
        if energy:
            fr["energy"] = rng.random(n).astype(dtype)
        for name, shape in (extra or {}).items():
            fr[name] = rng.random((n,) + tuple(shape)).astype(dtype)
        frames.append(fr)
    return frames


def write_file(path, *, n=7, dim=2, nframes=3, dtype=np.float32, energy=False, extra=None,
               **kw):
    frames = make_frames(n, dim, nframes, dtype, energy=energy, extra=extra)
    mass = np.linspace(1.0, 2.0, n).astype(dtype)
    kind = np.zeros(n, dtype=np.int64)
    kind[-2:] = 1
    with FrameWriter(path, dim=dim, n=n, config_toml=CONFIG, mass=mass, kind=kind,
                     energy=energy, version="0.1.0", extra_fields=extra, **kw) as w:
        for fr in frames:
            w.append(**fr)
        assert w.n_frames == nframes
    return frames, mass, kind


@pytest.mark.parametrize("dim,dtype", [(2, np.float32), (1, np.float64), (3, np.float64)])
def test_round_trip(tmp_path, dim, dtype):
    path = tmp_path / "run.h5"
    frames, mass, kind = write_file(path, dim=dim, dtype=dtype, energy=True)
    data = read(path)
    np.testing.assert_array_equal(data["time"], [fr["time"] for fr in frames])
    np.testing.assert_array_equal(data["step"], [fr["step"] for fr in frames])
    for name in FRAME_FIELDS + ("energy",):
        expected = np.stack([fr[name] for fr in frames])
        assert data[name].dtype == np.dtype(dtype), name
        np.testing.assert_array_equal(data[name], expected, err_msg=name)
    np.testing.assert_array_equal(data["mass"], mass)
    np.testing.assert_array_equal(data["kind"], kind)
    assert data["attrs"]["dim"] == dim
    assert data["attrs"]["config"] == CONFIG

    for idx in (0, 1, -1):
        fr = read_frame(path, idx)
        ref = frames[idx]
        assert fr["time"] == ref["time"]
        assert fr["step"] == ref["step"]
        for name in FRAME_FIELDS + ("energy",):
            np.testing.assert_array_equal(fr[name], ref[name], err_msg=name)
    np.testing.assert_array_equal(read_frame(path)["position"], frames[-1]["position"])
    with pytest.raises(IndexError):
        read_frame(path, 3)
    with pytest.raises(TypeError, match=r"frame index 1.7: give an int"):
        read_frame(path, 1.7)  # a time, or a typo: it read frame 1
    assert read_frame(path, np.int64(1))["step"] == frames[1]["step"]


def test_layout_attrs_dtypes_chunking(tmp_path):
    path = tmp_path / "run.h5"
    n, dim, nf = 7, 2, 3
    write_file(path, n=n, dim=dim, nframes=nf, dtype=np.float32,
               attrs={"git_commit": "abc123", "seed": 42})
    with h5py.File(path, "r") as f:
        assert f.attrs["jaxsph_version"] == "0.1.0"
        assert isinstance(f.attrs["jaxsph_version"], str)
        assert f.attrs["dim"] == dim
        assert f.attrs["config"] == CONFIG
        assert f.attrs["git_commit"] == "abc123"
        assert f.attrs["seed"] == 42
        assert set(f.keys()) == {"time", "step", "position", "velocity", "density",
                                 "pressure", "mass", "kind"}
        assert f["time"].shape == (nf,) and f["time"].dtype == np.float64
        assert f["step"].shape == (nf,) and f["step"].dtype == np.int64
        assert f["kind"].shape == (n,) and f["kind"].dtype == np.int8
        assert f["mass"].shape == (n,) and f["mass"].dtype == np.float32
        shapes = {"position": (nf, n, dim), "velocity": (nf, n, dim),
                  "density": (nf, n), "pressure": (nf, n)}
        for name, shape in shapes.items():
            ds = f[name]
            assert ds.shape == shape, name
            assert ds.dtype == np.float32, name
            assert ds.maxshape == (None,) + shape[1:], name
            assert ds.chunks == (1,) + shape[1:], name
            assert ds.compression == "gzip", name
            assert ds.compression_opts == 4, name
            assert ds.shuffle, name
        for name in ("time", "step"):
            assert f[name].maxshape == (None,)
    attrs = read(path)["attrs"]
    assert attrs == {"jaxsph_version": "0.1.0", "dim": 2, "config": CONFIG,
                     "git_commit": "abc123", "seed": 42}


def test_no_compression(tmp_path):
    path = tmp_path / "run.h5"
    write_file(path, compression=None)
    with h5py.File(path, "r") as f:
        assert f["position"].compression is None
        assert not f["position"].shuffle


def test_refuses_existing_file_and_overwrite(tmp_path):
    path = tmp_path / "run.h5"
    write_file(path, nframes=3)
    with pytest.raises(OutputExistsError) as excinfo:
        write_file(path, nframes=1)
    msg = str(excinfo.value)
    assert str(path) in msg
    assert "--overwrite" in msg
    assert read(path)["time"].shape == (3,)  # untouched

    frames, _, _ = write_file(path, nframes=1, overwrite=True)
    data = read(path)
    assert data["time"].shape == (1,)
    np.testing.assert_array_equal(data["position"][0], frames[0]["position"])
    assert len(ET.parse(path.with_suffix(".xdmf")).getroot().findall(".//Grid/Grid")) == 1


def test_unwritable_directory(tmp_path):
    blocker = tmp_path / "not_a_dir"
    blocker.write_text("x")
    path = blocker / "run.h5"
    with pytest.raises(OSError) as excinfo:
        write_file(path)
    assert str(path) in str(excinfo.value)

    missing = tmp_path / "missing" / "run.h5"
    with pytest.raises(OSError) as excinfo:
        write_file(missing)
    assert str(missing) in str(excinfo.value)


def test_energy_absent_when_disabled(tmp_path):
    path = tmp_path / "run.h5"
    write_file(path, energy=False)
    data = read(path)
    assert "energy" not in data
    assert "energy" not in read_frame(path)
    with h5py.File(path, "r") as f:
        assert "energy" not in f
    with FrameWriter(tmp_path / "b.h5", dim=2, n=3, config_toml=CONFIG, mass=1.0, kind=0,
                     energy=False, version="0.1.0") as w:
        fr = make_frames(3, 2, 1, np.float64)[0]
        with pytest.raises(ValueError):
            w.append(**fr, energy=np.zeros(3))
    with FrameWriter(tmp_path / "c.h5", dim=2, n=3, config_toml=CONFIG, mass=1.0, kind=0,
                     energy=True, version="0.1.0") as w:
        with pytest.raises(ValueError):
            w.append(**fr)
        assert w.n_frames == 0


def test_extra_fields(tmp_path):
    path = tmp_path / "run.h5"
    extra = {"h": (), "stress": (2, 2)}
    frames, _, _ = write_file(path, n=5, extra=extra, dtype=np.float64)
    data = read(path)
    assert data["h"].shape == (3, 5)
    assert data["stress"].shape == (3, 5, 2, 2)
    np.testing.assert_array_equal(data["h"], np.stack([fr["h"] for fr in frames]))
    np.testing.assert_array_equal(data["stress"], np.stack([fr["stress"] for fr in frames]))
    fr = read_frame(path, 1)
    np.testing.assert_array_equal(fr["stress"], frames[1]["stress"])
    with h5py.File(path, "r") as f:
        assert f["h"].chunks == (1, 5)
        assert f["h"].maxshape == (None, 5)
    root = ET.parse(path.with_suffix(".xdmf")).getroot()
    names = {a.get("Name") for a in root.find(".//Grid/Grid").findall("Attribute")}
    assert "h" in names


def test_append_validation(tmp_path):
    with FrameWriter(tmp_path / "v.h5", dim=2, n=4, config_toml=CONFIG, mass=np.ones(4),
                     kind=np.zeros(4), energy=False, version="0.1.0",
                     extra_fields={"h": ()}) as w:
        fr = make_frames(4, 2, 1, np.float64)[0]
        with pytest.raises(ValueError):
            w.append(**fr)  # missing h
        with pytest.raises(TypeError):
            w.append(**fr, h=np.ones(4), bogus=np.ones(4))
        with pytest.raises(ValueError):
            w.append(**{**fr, "position": np.zeros((4, 3))}, h=np.ones(4))
        assert w.n_frames == 0
        w.append(**fr, h=np.ones(4))
        assert w.n_frames == 1
    w.close()  # idempotent
    with pytest.raises(ValueError):
        w.append(**fr, h=np.ones(4))
    assert read(tmp_path / "v.h5")["time"].shape == (1,)


def _xdmf_grids(xdmf_path):
    root = ET.parse(xdmf_path).getroot()
    assert root.tag == "Xdmf" and root.get("Version") == "3.0"
    coll = root.find("Domain/Grid")
    assert coll.get("GridType") == "Collection"
    assert coll.get("CollectionType") == "Temporal"
    return coll.findall("Grid")


@pytest.mark.parametrize("dim,geom", [(1, "X_Y"), (2, "XY"), (3, "XYZ")])
def test_xdmf_sidecar(tmp_path, dim, geom):
    path = tmp_path / "out" / "run.h5"
    path.parent.mkdir()
    n = 6
    frames, _, _ = write_file(path, n=n, dim=dim, energy=True, dtype=np.float32)
    xdmf = tmp_path / "out" / "run.xdmf"
    assert xdmf.exists()
    grids = _xdmf_grids(xdmf)
    assert len(grids) == len(frames)
    times = [float(g.find("Time").get("Value")) for g in grids]
    assert times == [fr["time"] for fr in frames]
    for fi, g in enumerate(grids):
        assert g.get("GridType") == "Uniform"
        topo = g.find("Topology")
        assert topo.get("TopologyType") == "Polyvertex"
        assert topo.get("NumberOfElements") == str(n)
        geometry = g.find("Geometry")
        assert geometry.get("GeometryType") == geom
        slabs = geometry.findall("DataItem")
        assert len(slabs) == (2 if dim == 1 else 1)
        for slab in slabs:
            assert slab.get("ItemType") == "HyperSlab"
            sel, src = slab.findall("DataItem")
            start = [int(v) for v in sel.text.split()][: 3]
            assert start[0] == fi  # selects frame fi
            assert src.text.strip() == "run.h5:/position"  # relative reference
            assert src.get("Format") == "HDF"
            assert src.get("Precision") == "4"
        attrs = {a.get("Name"): a for a in g.findall("Attribute")}
        assert attrs["velocity"].get("AttributeType") == ("Scalar" if dim == 1 else "Vector")
        for name in ("density", "pressure", "energy"):
            assert attrs[name].get("AttributeType") == "Scalar"
            sel, src = attrs[name].find("DataItem").findall("DataItem")
            assert int(sel.text.split()[0]) == fi
            assert src.text.strip() == f"run.h5:/{name}"
    # every HDF reference points to an existing dataset of matching shape
    with h5py.File(path, "r") as f:
        for item in ET.parse(xdmf).getroot().iter("DataItem"):
            if item.get("Format") == "HDF":
                fname, dset = item.text.strip().split(":")
                assert fname == "run.h5"
                dims = tuple(int(v) for v in item.get("Dimensions").split())
                assert f[dset].shape == dims


def test_xdmf_updated_after_each_append(tmp_path):
    path = tmp_path / "run.h5"
    frames = make_frames(4, 2, 3, np.float64)
    with FrameWriter(path, dim=2, n=4, config_toml=CONFIG, mass=1.0, kind=0, energy=False,
                     version="0.1.0") as w:
        assert len(_xdmf_grids(path.with_suffix(".xdmf"))) == 0
        for k, fr in enumerate(frames, start=1):
            w.append(**fr)
            grids = _xdmf_grids(path.with_suffix(".xdmf"))
            assert len(grids) == k
            assert float(grids[-1].find("Time").get("Value")) == fr["time"]


def test_killed_writer_leaves_readable_file(tmp_path):
    path = tmp_path / "killed.h5"
    script = textwrap.dedent(f"""
        import os, numpy as np
        from jaxsph.output import FrameWriter
        w = FrameWriter({str(path)!r}, dim=2, n=50, config_toml="x = 1", mass=np.ones(50),
                        kind=np.zeros(50), energy=True, version="0.1.0",
                        extra_fields={{"h": ()}})
        for i in range(2):
            v = np.full((50, 2), float(i), dtype=np.float32)
            s = np.full(50, float(i), dtype=np.float32)
            w.append(time=0.5 * i, step=i, position=v, velocity=v, density=s,
                     pressure=s, energy=s, h=s)
        os._exit(1)
    """)
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO_ROOT), env.get("PYTHONPATH", "")])
    proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 1, proc.stderr
    data = read(path)
    np.testing.assert_array_equal(data["time"], [0.0, 0.5])
    np.testing.assert_array_equal(data["step"], [0, 1])
    assert data["position"].shape == (2, 50, 2)
    for i in range(2):
        np.testing.assert_array_equal(data["position"][i], np.full((50, 2), float(i)))
        np.testing.assert_array_equal(data["h"][i], np.full(50, float(i)))
    assert read_frame(path)["step"] == 1
    assert len(_xdmf_grids(path.with_suffix(".xdmf"))) == 2


DRIFT = """
[scene]
name = "drift"
dim = 2
[domain]
lo = [0.0, 0.0]
hi = [1.0, 1.0]
periodic = [true, true]
[eos]
type = "tait"
rho0 = 1.0
c0 = 10.0
[[block]]
lo = [0.0, 0.0]
hi = [1.0, 1.0]
dx = 0.1
density = 1.0
velocity = [1.0, 0.3]
[time]
t_end = 0.2
output_every = 0.01
"""


def test_written_positions_on_periodic_axes_lie_in_the_box():
    """A uniform periodic drift: the run folds positions at each neighbour block's start,
    so at a frame's end some particles have crossed hi; the frames written must hold them
    folded into [lo, hi) (the run's own carry is left as it is)."""
    from jaxsph.scene import loads
    from jaxsph.simulate import Simulation
    sc = loads(DRIFT)
    outside, written = [], []
    sim = Simulation(sc.cfg, sc.state, sc.params, t_frame=sc.t_frame, n_frames=sc.n_frames,
                     steps_per_frame=sc.steps_per_frame, log=lambda m: None)

    def writer(state, aux, t, step):
        x = np.asarray(sim.carry.state.x)
        outside.append(int(np.sum((x < 0.0) | (x >= 1.0))))
        written.append(np.asarray(state.x))
        d = (np.asarray(state.x) - x + 0.5) % 1.0 - 0.5  # the same place, periodically
        assert np.max(np.abs(d)) < 1e-6

    sim.run(writer=writer)
    assert sum(outside) > 0  # the carry did hold crossed particles at some frames
    w = np.stack(written)
    assert np.all((w >= 0.0) & (w < 1.0))
