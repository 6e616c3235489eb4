"""Nothing lost: interrupted runs keep every completed frame, and ``--resume`` continues
bitwise (float64, same machine) from the last frame."""
import os
import shlex
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest

from jaxsph import output
from jaxsph.cli import main

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SOD = os.path.join(ROOT, "cases", "sod_shock_tube_1d.toml")
TG = os.path.join(ROOT, "cases", "taylor_green_2d.toml")

SOD_ARGS = ["--t-end", "0.02", "--set", "time.output_every=0.01"]
TG_ARGS = ["--t-end", "0.02", "--set", "time.output_every=0.01", "--set", "block.0.dx=0.05",
           "--set", 'scene.dtype="float64"']


def _interrupt_after(monkeypatch, frames, signum=signal.SIGINT):
    """Send ``signum`` to this process once ``frames`` frames are in the file."""
    append = output.FrameWriter.append

    def append_then_signal(self, **kw):
        append(self, **kw)
        if self.n_frames == frames:
            os.kill(os.getpid(), signum)

    monkeypatch.setattr(output.FrameWriter, "append", append_then_signal)


def _final(path):
    ck = output.read_checkpoint(path)
    with h5py.File(path, "r") as f:
        frames = {k: f[k][()] for k in ("time", "step", "position", "velocity", "density")}
    return ck, frames


def _assert_bitwise(a, b):
    (cka, fa), (ckb, fb) = a, b
    assert cka["step"] == ckb["step"]
    np.testing.assert_array_equal(fa["step"], fb["step"])
    np.testing.assert_array_equal(fa["time"], fb["time"])
    for k in ("position", "velocity", "density"):
        np.testing.assert_array_equal(fa[k], fb[k], err_msg=k)
    assert sorted(cka["arrays"]) == sorted(ckb["arrays"])
    for k in cka["arrays"]:  # the whole carry: state, rates, aux; the neighbour list
        np.testing.assert_array_equal(cka["arrays"][k], ckb["arrays"][k], err_msg=k)


CASES = {"sod_1d": (SOD, SOD_ARGS), "tg_2d": (TG, TG_ARGS)}


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """One uninterrupted run per case, shared by the tests below."""
    runs = {}

    def get(name):
        if name not in runs:
            scene, args = CASES[name]
            path = str(tmp_path_factory.mktemp(name) / "full.h5")
            assert main(["run", scene, "--out", path, "--quiet", *args]) == 0
            runs[name] = path
        return runs[name]

    return get


@pytest.mark.parametrize("name", ["sod_1d", pytest.param("tg_2d", marks=pytest.mark.slow)])
def test_interrupted_run_resumes_bitwise(tmp_path, monkeypatch, capsys, uninterrupted, name):
    """Two frames of Sod (900 particles, all pairs) and of Taylor-Green (400, cell list),
    float64: SIGINT after the first computed frame, then --resume; every stored frame and
    the whole final carry equal the uninterrupted run's bit for bit."""
    scene, args = CASES[name]
    full, part = uninterrupted(name), str(tmp_path / "part.h5")
    before = signal.getsignal(signal.SIGINT)  # conftest: default_int_handler, as in a shell
    with monkeypatch.context() as m:
        _interrupt_after(m, 2)  # the initial frame and one more
        rc = main(["run", scene, "--out", part, "--quiet", *args])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 130, err
    assert err[-1].startswith("jaxsph: stopped by SIGINT after step "), err
    # the hint repeats --t-end and --set: "--resume part" alone ran to the scene's t_end
    hint = err[-1].split(f"2 frames kept in {part} (continue with: ")[1].rstrip(")")
    assert shlex.split(hint) == ["jaxsph", "run", scene, "--resume", part, *args], hint
    assert len(output.read(part)["time"]) == 2
    assert signal.getsignal(signal.SIGINT) is before, signal.getsignal(signal.SIGINT)
    assert main([*shlex.split(hint)[1:], "--quiet"]) == 0, capsys.readouterr()
    _assert_bitwise(_final(full), _final(part))


def test_an_ignored_sigint_stays_ignored(tmp_path, monkeypatch, capsys, uninterrupted):
    """A run started with SIGINT ignored (a background job of a script, ``jaxsph run ...
    &``: the shell ignores SIGINT for it, so that a Ctrl-C meant for the script does not
    reach it) leaves it ignored: a SIGINT after the second frame does not stop it, every
    frame equals the uninterrupted run's, and SIGINT is still ignored after it.  Before,
    the run installed its stop handler anyway (and the interrupted-run test above failed
    whenever the suite itself was started in the background: its workers inherit the
    ignored SIGINT)."""
    path = str(tmp_path / "bg.h5")
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with monkeypatch.context() as m:
            _interrupt_after(m, 2)
            rc = main(["run", SOD, "--out", path, "--quiet", *SOD_ARGS])
        assert rc == 0, capsys.readouterr().err
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, old)
    _assert_bitwise(_final(uninterrupted("sod_1d")), _final(path))


@pytest.mark.slow
def test_resume_extends_a_finished_run_bitwise(tmp_path, uninterrupted):
    """A Sod run to t = 0.01 resumed to t = 0.02 equals one run to 0.02 (t_end may grow)."""
    part = str(tmp_path / "part.h5")
    short = ["--t-end", "0.01"] + SOD_ARGS[2:]
    assert main(["run", SOD, "--out", part, "--quiet", *short]) == 0
    assert main(["run", SOD, "--resume", part, "--quiet", *SOD_ARGS]) == 0
    _assert_bitwise(_final(uninterrupted("sod_1d")), _final(part))
    with h5py.File(part) as a, h5py.File(uninterrupted("sod_1d")) as b:  # the run it holds
        assert a.attrs["config"] == b.attrs["config"] and "t_end = 0.02" in a.attrs["config"]


@pytest.mark.parametrize("drop_output_every, frame", [(True, 0.0005), (False, 0.01)],
                         ids=["default_t_end_over_20", "clipped_to_t_end"])
def test_resume_extends_a_run_with_its_own_frames(tmp_path, capsys, drop_output_every, frame):
    """Extending a run with --t-end keeps its frame length (and dt): where output_every
    was left at its default (t_end / 20) and where it exceeded t_end (one frame of t_end,
    the case file's 0.05 here), the resumed file equals one run to the new t_end with
    that frame length given, bitwise. Before, the new t_end's own frames moved dt (or
    the steps per frame) and the resume was refused as another scene."""
    scene = TG
    if drop_output_every:
        scene = str(tmp_path / "tg.toml")
        text = open(TG).read()
        assert "output_every = 0.05\n" in text
        open(scene, "w").write(text.replace("output_every = 0.05\n", ""))
    base = ["--set", "block.0.dx=0.1", "--set", 'scene.dtype="float64"']
    part, whole = str(tmp_path / "part.h5"), str(tmp_path / "whole.h5")
    assert main(["run", scene, "--out", part, "--quiet", "--t-end", "0.01", *base]) == 0
    assert main(["run", scene, "--resume", part, "--quiet", "--t-end", "0.02", *base]) == 0
    assert main(["run", scene, "--out", whole, "--quiet", "--t-end", "0.02",
                 "--set", f"time.output_every={frame}", *base]) == 0
    capsys.readouterr()
    ck, frames = _final(part)
    assert len(frames["time"]) == round(0.02 / frame) + 1
    _assert_bitwise(_final(whole), (ck, frames))


def test_resume_to_a_t_end_that_rounds_dt_differently(tmp_path, capsys):
    """t_frame = t_end / n_frames: 0.006 / 2 is 0.003 but 0.009 / 3 is 0.0029999999999999996,
    so extending a Sod run from 0.006 to 0.009 moved dt by an ulp, and the resume was
    refused ("written for another scene: time.dt"). It now goes on with the file's own
    dt: frames at 0.003, 0.006, 0.009 (to the ulp) and the same solution, to round-off, as
    one run to 0.009."""
    every = ["--set", "time.output_every=0.003"]
    part, whole = str(tmp_path / "part.h5"), str(tmp_path / "whole.h5")
    assert main(["run", SOD, "--out", part, "--quiet", "--t-end", "0.006", *every]) == 0
    capsys.readouterr()
    assert main(["run", SOD, "--resume", part, "--t-end", "0.009", *every]) == 0, \
        capsys.readouterr().err
    # the summary counts this call's frames (it gave the file's 4 as written)
    assert f"jaxsph: wrote 1 frame to {part} (4 in all) (" in capsys.readouterr().err
    assert main(["run", SOD, "--out", whole, "--quiet", "--t-end", "0.009", *every]) == 0
    a, b = output.read(part), output.read(whole)
    import tomllib
    with h5py.File(part) as f:
        dt = tomllib.loads(f.attrs["config"])["time"]["dt"]
        steps = f["step"][()]
    assert 0.009 / 3 != 0.003 and dt * steps[1] == pytest.approx(0.003, rel=1e-15)
    np.testing.assert_array_equal(a["time"], steps * dt)  # the first run's dt throughout
    np.testing.assert_allclose(a["time"], b["time"], rtol=1e-14)
    for k in ("position", "velocity", "density"):
        np.testing.assert_allclose(a[k], b[k], rtol=1e-9, atol=1e-12, err_msg=k)


def test_resume_refuses_another_scene(tmp_path, capsys, uninterrupted):
    part = str(tmp_path / "tg.h5")
    with open(uninterrupted("tg_2d"), "rb") as src, open(part, "wb") as dst:
        dst.write(src.read())
    capsys.readouterr()
    before = output.read(part)
    rc = main(["run", TG, "--resume", part, "--quiet", *TG_ARGS, "--set", "sph.h_factor=1.4"])
    assert rc == 2
    assert capsys.readouterr().err.strip() == (
        f"jaxsph: error: {part}: cannot resume: the file was written for another scene: "
        f"sph.h_factor: 1.3 in the file, 1.4 here")
    # another precision: named as such (its numbers print differently, c0 came first)
    rc = main(["run", TG, "--resume", part, "--quiet", *TG_ARGS, "--set",
               'scene.dtype="float32"'])
    assert rc == 2
    assert capsys.readouterr().err.strip() == (
        f"jaxsph: error: {part}: cannot resume: the file was written for another scene: "
        f"scene.dtype: 'float64' in the file, 'float32' here")
    # a new frame length is named as such, not by the dt that follows from it
    rc = main(["run", TG, "--resume", part, "--quiet", *TG_ARGS, "--set",
               "time.output_every=0.004"])
    assert rc == 2
    assert capsys.readouterr().err.strip().endswith(
        "the file was written for another scene: time.output_every: 0.01 in the file, "
        "0.004 here")
    rc = main(["run", TG, "--resume", part, "--quiet", *TG_ARGS, "--set", "block.0.dx=0.1"])
    assert rc == 2
    assert capsys.readouterr().err.strip() == (
        f"jaxsph: error: {part}: cannot resume: the file holds 400 particles, the scene 100")
    rc = main(["run", TG, "--resume", str(tmp_path / "none.h5"), "--quiet", *TG_ARGS])
    assert rc == 2
    assert "cannot resume: no such file" in capsys.readouterr().err
    rc = main(["run", TG, "--resume", part, "--quiet", *TG_ARGS])  # already complete
    assert rc == 0
    after = output.read(part)  # a refused resume leaves the file as it was
    np.testing.assert_array_equal(before["position"], after["position"])


# --- real signals to a real process ----------------------------------------------------
LONG = """\
[scene]
name = "wave"
dim = 1
dtype = "float64"
[domain]
lo = [0.0]
hi = [1.0]
periodic = [true]
[sph]
smoothing = "variable"
h_factor = 2.0
integrator = "leapfrog"
[eos]
type = "gamma_law"
[effects]
artificial_viscosity = { alpha = 1.0, beta = 2.0 }
energy = {}
[[block]]
lo = [0.0]
hi = [1.0]
dx = 0.02
density = 1.0
pressure = 1.0
velocity = ["0.1*sin(2*pi*x)"]
[time]
t_end = 1000.0
output_every = 0.01
"""


def _start(tmp_path):
    scene = tmp_path / "wave.toml"
    scene.write_text(LONG)
    out = tmp_path / "wave.h5"
    proc = subprocess.Popen([sys.executable, "-m", "jaxsph.cli", "run", str(scene), "--out",
                             str(out), "--quiet"], cwd=ROOT, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": ROOT})
    return proc, out


def _wait_frames(proc, out, n, timeout=120.0):
    """Wait until the XDMF sidecar (rewritten after each flushed frame) lists n frames."""
    xdmf = out.with_suffix(".xdmf")
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        assert proc.poll() is None, proc.stderr.read()
        if xdmf.exists() and xdmf.read_text().count('GridType="Uniform"') >= n:
            return
        time.sleep(0.05)
    proc.kill()
    raise AssertionError("no frames in time")


@pytest.mark.parametrize("signum,status", [
    pytest.param(signal.SIGINT, 130, marks=pytest.mark.slow),  # in-process above
    (signal.SIGTERM, 143)], ids=["SIGINT", "SIGTERM"])
def test_signal_closes_the_file_with_every_frame(tmp_path, signum, status):
    proc, out = _start(tmp_path)
    _wait_frames(proc, out, 3)
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == status, err
    assert "Traceback" not in err
    line = err.strip().splitlines()[-1]
    d = output.read(out)
    nf = len(d["time"])
    assert nf >= 3
    assert line.startswith(f"jaxsph: stopped by {signal.Signals(signum).name} after step "
                           f"{d['step'][-1]} "), line
    assert line.endswith(f"{nf} frames kept in {out} (continue with: jaxsph run "
                         f"{tmp_path / 'wave.toml'} --resume {out})")
    assert np.all(np.isfinite(d["position"])) and d["position"].shape[0] == nf
    assert output.read_checkpoint(out)["step"] == d["step"][-1]


def test_sigkill_leaves_every_completed_frame(tmp_path):
    proc, out = _start(tmp_path)
    _wait_frames(proc, out, 4)
    proc.kill()
    proc.communicate(timeout=60)
    xdmf_frames = out.with_suffix(".xdmf").read_text().count('GridType="Uniform"')
    d = output.read(out)
    nf = len(d["time"])
    assert nf >= xdmf_frames >= 4  # every frame the sidecar had seen flushed is there
    assert d["position"].shape[0] == nf and np.all(np.isfinite(d["energy"]))
    np.testing.assert_allclose(d["time"], 0.01 * np.arange(nf), rtol=1e-12)
    ck = output.read_checkpoint(out)  # and a resume point for the last of them
    assert ck["step"] == d["step"][-1]


def test_a_second_signal_stops_a_long_frame_at_once(tmp_path):
    """One frame of the wave is 19 million steps (t_end 1e5 in one frame, minutes).
    The first SIGTERM is for 'after this frame'; the second must end the process at once
    with the file closed: the Python handlers used to wait for the compiled frame, and
    then the interpreter's exit waited for it again (184 s in a 500,000-step frame)."""
    scene = tmp_path / "wave.toml"
    scene.write_text(LONG.replace("output_every = 0.01", "output_every = 1e5")
                     .replace("t_end = 1000.0", "t_end = 1e5"))
    out = tmp_path / "wave.h5"
    proc = subprocess.Popen([sys.executable, "-m", "jaxsph.cli", "run", str(scene), "--out",
                             str(out), "--quiet"], cwd=ROOT, stderr=subprocess.PIPE,
                            text=True, env={**os.environ, "PYTHONPATH": ROOT})
    _wait_frames(proc, out, 1)  # the initial frame is written: the long frame has begun
    time.sleep(1.0)
    assert proc.poll() is None
    proc.send_signal(signal.SIGTERM)
    time.sleep(0.5)
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    try:
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert time.monotonic() - t0 < 10.0, err
    assert proc.returncode == 143 and "Traceback" not in err, err
    assert "jaxsph: stopped by SIGTERM" in err and "1 frame kept" in err, err
    assert len(output.read(out)["time"]) == 1  # the initial state, readable


def test_resume_keeps_whole_frames_and_the_first_commands_output_every(tmp_path, capsys):
    """User testing (12-24): a --t-end between frames was refused as 'another scene:
    time.dt' (keys the user never set); the first command's --set time.output_every
    repeated on resume was refused where it exceeded the first t_end (one frame); the
    'nothing to do' line counted the scene's frames, not the file's."""
    small = ["--set", "block.0.dx=0.1", "--quiet"]
    a = str(tmp_path / "a.h5")
    assert main(["run", TG, *small, "--set", "time.output_every=0.01", "--t-end", "0.02",
                 "--out", a]) == 0
    capsys.readouterr()
    rc = main(["run", TG, *small, "--set", "time.output_every=0.01", "--resume", a,
               "--t-end", "0.035"])
    assert rc == 2 and ("cannot resume: t_end = 0.035 is not a whole number of the file's "
                        "frames (0.01 each): give --t-end 0.03 or 0.04") in capsys.readouterr().err
    assert main(["run", TG, "--set", "block.0.dx=0.1", "--resume", a, "--t-end", "0.02"]) == 0
    assert ("already holds 2 frames after the initial one, to t = 0.02 (t_end here 0.02); "
            "nothing to do") in capsys.readouterr().err
    # a t_end before the file's end, between its frames: nothing to do (it was told to
    # give --t-end 0, which is refused, or 0.01, which the file holds)
    rc = main(["run", TG, "--set", "block.0.dx=0.1", "--set", "time.output_every=0.01",
               "--resume", a, "--t-end", "0.005"])
    assert rc == 0 and ("already holds 2 frames after the initial one, to t = 0.02 (t_end "
                        "here 0.005); nothing to do") in capsys.readouterr().err
    # but another scene is refused first, whatever its t_end (a review: it said nothing
    # to do)
    rc = main(["run", TG, "--set", "block.0.dx=0.1", "--set", "time.output_every=0.01",
               "--set", "effects.physical_viscosity.mu=0.5", "--resume", a, "--t-end", "0.005"])
    assert rc == 2 and ("the file was written for another scene: "
                        "effects.physical_viscosity.mu") in capsys.readouterr().err
    rc = main(["run", TG, *small, "--set", "time.output_every=0.01", "--resume", a,
               "--t-end", "0.025"])  # only the later frame is offered
    assert rc == 2 and ("t_end = 0.025 is not a whole number of the file's frames (0.01 "
                        "each): give --t-end 0.03\n") in capsys.readouterr().err
    b = str(tmp_path / "b.h5")
    once = [*small, "--set", "time.output_every=1"]  # above t_end: one frame of 0.01
    assert main(["run", TG, *once, "--t-end", "0.01", "--out", b]) == 0
    assert main(["run", TG, *once, "--resume", b, "--t-end", "0.03"]) == 0, \
        capsys.readouterr().err
    np.testing.assert_allclose(output.read(b)["time"], [0.0, 0.01, 0.02, 0.03], rtol=1e-9)

    # the file's output_every stays as written: 0.07 / 5 frames is 0.014000000000000002
    c = str(tmp_path / "c.h5")
    assert main(["run", TG, *small, "--set", "time.output_every=0.014", "--t-end", "0.07",
                 "--out", c]) == 0
    assert main(["run", TG, *small, "--resume", c, "--t-end", "0.084"]) == 0
    with h5py.File(c, "r") as f:
        assert "output_every = 0.014\n" in f.attrs["config"], f.attrs["config"]
