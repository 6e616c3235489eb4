"""Malformed input through the CLI: one line ``jaxsph: error: FILE: key: message``, exit
status 2, no traceback.  Each row names the exact (stable) text the message must hold.

The rows run in-process (``jaxsph.cli.main``); a few run as a real subprocess to check
the exit status and the absence of a traceback end to end.  Non-positive mass is not a
row of its own: a block's mass is ``density * dx**dim``, so the density and dx rows
cover it.
"""
import math
import os
import re
import subprocess
import sys

import pytest

from jaxsph.cli import main

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

#: a 20-particle 1D gas: cheap to validate (the rows that reach the time-step limits
#: compile its right-hand side)
BASE = """\
[scene]
name = "tiny"
dim = 1
dtype = "float64"

[domain]
lo = [0.0]
hi = [1.0]

[sph]
smoothing = "variable"
h_factor = 2.0
integrator = "leapfrog"

[eos]
type = "gamma_law"
gamma = 1.4

[effects]
artificial_viscosity = { alpha = 1.0, beta = 2.0 }
energy = { form = "asymmetric" }

[[block]]
name = "gas"
lo = [0.0]
hi = [1.0]
dx = 0.05
density = 1.0
pressure = 1.0

[time]
t_end = 0.01
output_every = 0.005
"""

SECOND_BLOCK = """
[[block]]
name = "copy"
lo = [0.0]
hi = [0.5]
dx = 0.05
density = 1.0
pressure = 1.0
"""

WALL_FRAME = """
[[block]]
name = "ends"
kind = "wall"
shape = "frame"
sides = ["left", "right"]
lo = [0.0]
hi = [1.0]
dx = 0.05
density = 1.0
pressure = 1.0
"""

# the cfl_viscous limit of BASE at rest: 0.25 h / (c (1 + 0.6 alpha)), h = 2 dx = 0.1,
# c = sqrt(gamma p / rho) (Monaghan & Kos 1999); the periodic check needs
# 2 (kappa + skin) h_max with h_max = 1.5 * 2 * (m/rho) at dx = 0.2: 2 * 2.3 * 0.6
CFL_LIMIT = 0.25 * 0.1 / (math.sqrt(1.4) * (1 + 0.6 * 1.0))
PERIODIC_NEED = 2 * (2.0 + 0.3) * 1.5 * 2.0 * 0.2


def S(*pairs):
    """--set arguments."""
    out = []
    for p in pairs:
        out += ["--set", p]
    return out


# (id, extra CLI arguments, text edit (old, new) or None, expected message text)
# {scene} stands for the scene file's path.
ROWS = [
    # unknown names, with the closest valid one
    ("kernel", S('sph.kernel="cubc"'), None,
     "{scene}: sph.kernel: unknown value 'cubc' (did you mean 'cubic_spline'?)"),
    ("effect", S("effects.visc=true"), None,
     "{scene}: effects.visc: unknown effect (did you mean 'artificial_viscosity'?)"),
    ("eos", S('eos.type="gama_law"'), None,
     "{scene}: eos.type: unknown value 'gama_law' (did you mean 'gamma_law'?)"),
    ("integrator", S('sph.integrator="leapfrg"'), None,
     "{scene}: sph.integrator: unknown value 'leapfrg' (did you mean 'leapfrog'?)"),
    ("energy-form", S('effects.energy.form="symetric"'), None,
     "{scene}: effects.energy.form: unknown value 'symetric' (did you mean 'symmetric'?)"),
    ("symmetrisation", S('sph.symmetrisation="harmonik"'), None,
     "{scene}: sph.symmetrisation: unknown value 'harmonik' (did you mean 'harmonic'?)"),
    ("kind", S('block.0.kind="wal"'), None,
     "{scene}: block[0].kind: unknown value 'wal' (did you mean 'wall'?)"),
    ("unknown-key", S('sph.smothing="variable"'), None,
     "{scene}: sph.smothing: unknown key (did you mean 'smoothing'?)"),
    ("unknown-section", S("tme.t_end=1.0"), None,
     "{scene}: tme: unknown section (did you mean 'time'?)"),
    ("unknown-effect-key", S("effects.artificial_viscosity.alpah=1.0"), None,
     "{scene}: effects.artificial_viscosity.alpah: unknown key (did you mean 'alpha'?)"),
    # missing required keys
    ("missing-dim", [], ("dim = 1\n", ""), "{scene}: scene.dim: missing required key"),
    ("missing-dx", [], ("dx = 0.05\n", ""), "{scene}: block[0].dx: missing required key"),
    ("missing-eos", [], ('type = "gamma_law"\n', ""), "{scene}: eos.type: missing required key"),
    ("missing-t_end", [], ("t_end = 0.01\n", ""), "{scene}: time.t_end: missing required key"),
    ("missing-density", [], ("density = 1.0\n", ""),
     "{scene}: block[0].density: missing required key"),
    ("missing-c0", S('eos.type="tait"', "effects.energy=false"), None,
     "{scene}: eos.c0: missing required key"),
    ("no-blocks", [], ("[[block]]", "[unused]"),
     "{scene}: unused: unknown section"),
    # wrong types and shapes
    ("type-dim", S('scene.dim="1"'), None, "{scene}: scene.dim: expected an integer, got str '1'"),
    ("type-dx", S('block.0.dx="a"'), None, "{scene}: block[0].dx: expected a number, got str 'a'"),
    ("type-periodic", S("domain.periodic=[1]"), None,
     "{scene}: domain.periodic: entry 0 must be true or false, got 1"),
    ("type-length", S("block.0.lo=[0.0, 1.0]"), None,
     "{scene}: block[0].lo: expected 1 values (one per axis), got 2"),
    ("type-dt", S('time.dt="fast"'), None,
     "{scene}: time.dt: expected a number or 'auto', got 'fast'"),
    ("type-block", S("block=1"), None, "{scene}: block: write particle blocks as [[block]]"),
    # non-positive h, dx, c, density (mass = density dx^d), t_end
    ("h-zero", S("sph.h_factor=0"), None, "{scene}: sph.h_factor: must be positive, got 0.0"),
    # kappa h no more than dx: each SPH sum held the particle alone (ran, exit 0)
    ("h-below-spacing", S("sph.h_factor=0.25"), None,
     "{scene}: sph.h_factor: h_factor 0.25 gives a kernel support kappa h = 0.025, no more "
     "than block[0]'s spacing dx = 0.05: no particle would reach a neighbour"),
    ("dx-negative", S("block.0.dx=-0.05"), None,
     "{scene}: block[0].dx: must be positive, got -0.05"),
    ("c0-negative", S('eos.type="tait"', "effects.energy=false", "eos.c0=-1.0"), None,
     "{scene}: eos.c0: must be positive, got -1.0"),
    ("density-zero", S("block.0.density=0"), None,
     "{scene}: block[0].density: must be positive (min 0)"),
    ("density-expression-negative", S('block.0.density="x - 0.5"'), None,
     "{scene}: block[0].density: must be positive (min -0.475)"),
    ("t_end-negative", ["--t-end", "-1"], None, "{scene}: time.t_end: must be positive, got -1.0"),
    # expressions
    ("expression-division", S('block.0.density="1/0"'), None,
     "{scene}: block[0].density: cannot evaluate '1/0': float division by zero"),
    ("expression-syntax", S('block.0.density="x +"'), None,
     "{scene}: block[0].density: cannot parse expression 'x +': invalid syntax"),
    ("expression-name", S('block.0.density="rho + 1"'), None,
     "{scene}: block[0].density: unknown name 'rho' in 'rho + 1'"),
    # geometry
    ("outside-domain", S("block.0.lo=[-0.5]"), None,
     "{scene}: block[0]: 10 particle(s) outside the domain, first at [-0.475]"),
    ("same-place", [], ("[time]", SECOND_BLOCK + "\n[time]"),
     "{scene}: block: two particles at the same place [0.025] (overlapping blocks?)"),
    ("periodic-short", S("domain.periodic=[true]", "block.0.dx=0.2"), None,
     f"{{scene}}: domain.hi: periodic axis 0 is 1 long, shorter than twice the kernel "
     f"support plus skin ({PERIODIC_NEED:.4g})"),
    # a frame wall's left/right rows lie beyond a periodic axis: it would wrap them in
    ("periodic-wall", S("domain.periodic=[true]"), ("[time]", WALL_FRAME + "\n[time]"),
     "{scene}: block[1]: 6 wall particle(s) beyond the domain on periodic axis 0, first at "
     "[-0.125]: the axis would wrap them into the fluid"),
    ("domain-empty", S("domain.hi=[0.0]"), None,
     "{scene}: domain.hi: hi[0] = 0.0 must exceed lo[0] = 0.0"),
    ("dx-not-whole", S("block.0.dx=0.03"), None,
     "{scene}: block[0].dx: the box [0.0]..[1.0] is not a whole number of spacings dx = 0.03"),
    # time step, EOS and energy
    ("cfl-above-one", S("time.cfl=5.0"), None,
     "{scene}: time.cfl: 5 would put dt above the time-step limit (dt = cfl x the smallest "
     "limit); give cfl <= 1 or set time.allow_dt_above_limit = true"),
    ("dt-above-limit", S("time.dt=1.0"), None,
     f"{{scene}}: time.dt: dt = 1 is above the cfl_viscous limit {CFL_LIMIT:.6g}"),
    ("gamma-law-no-energy", S("effects.energy=false"), None,
     "{scene}: effects.energy: EOS 'gamma_law' needs the internal energy: add [effects.energy]"),
    ("gamma-law-no-pressure", [], ("pressure = 1.0\n", ""),
     "{scene}: block[0]: EOS 'gamma_law' needs 'pressure' or 'energy' in every block"),
    # gamma = 1: p = (gamma - 1) rho u = 0 for any u, and u = p / 0 from the pressure
    ("gamma-law-gamma-one", S("eos.gamma=1.0"), None,
     "{scene}: eos.gamma: gamma must be > 1, got 1 with the 'gamma_law' EOS"),
    # a compiled term that adds nothing (as mu = 0 is refused)
    ("gravity-zero", S("effects.gravity=[0.0]"), None,
     "{scene}: effects.gravity: [0.0] adds no force: drop the key"),
    ("negative-energy", S("block.0.pressure=-1.0"), None,
     "{scene}: block[0].pressure: gives a negative internal energy (min -2.5)"),
    ("density-and-hydrostatic", S("block.0.hydrostatic={surface=1.0, g=9.81}"), None,
     "{scene}: block[0].hydrostatic: give either density or hydrostatic, not both"),
    ("symmetrisation-constant", S('sph.smoothing="constant"', 'sph.symmetrisation="harmonic"'),
     None, "{scene}: sph.symmetrisation: 'harmonic' pairs two smoothing lengths; with "
           "smoothing = 'constant' every pair has one h"),
    ("grad-h-constant", S('sph.smoothing="constant"', "sph.grad_h=true"), None,
     "{scene}: sph.grad_h: grad-h terms need smoothing = 'variable'"),
    ("grad-h-normalised", S('sph.density="normalised_summation"', "sph.grad_h=true"), None,
     "{scene}: sph.grad_h: grad-h terms need smoothing = 'variable' and density = "
     "'summation' (they solve h and the plain sum together), not 'variable' / "
     "'normalised_summation'"),
    # unreadable TOML, with its line
    ("toml-syntax", [], ('name = "tiny"', "name = "),
     "{scene}: not valid TOML: Invalid value (at line 2, column 8)"),
    # --set and argument syntax
    ("density-range-shape", S("guards.density_range=[0.5]"), None,
     "{scene}: guards.density_range: expected [min, max] with 0 <= min < max, got [0.5]"),
    ("density-range-start", S("guards.density_range=[0.5, 0.9]"), None,
     "{scene}: block[0]: the initial density (1 .. 1) is outside guards.density_range "
     "[0.5, 0.9]"),
    ("set-no-equals", S("scene"), None, "--set expects section.key=value, got 'scene'"),
    ("set-empty-key", S("=1"), None, "--set expects section.key=value, got '=1'"),
    ("set-into-value", S("scene.name.x=1"), None,
     "{scene}: scene.name.x: 'name' is a value, not a table"),
    ("set-no-block", S("block.3.dx=1.0"), None,
     "{scene}: block.3.dx: no block '3' (blocks: 0 to 0 or a name: gas)"),
    # a block addressed by its name reaches the block: its dx is then checked
    ("set-block-by-name", S("block.gas.dx=0.03"), None,
     "{scene}: block[0].dx: the box [0.0]..[1.0] is not a whole number of spacings dx = 0.03"),
    # delta-SPH's coefficient 2 delta h c0 read the default c0 = 1 of a gas
    ("density-diffusion-gas", S('sph.density="continuity"', "effects.density_diffusion={delta=0.1}"),
     None, "{scene}: effects.density_diffusion: density diffusion (delta-SPH) is for weakly "
           "compressible flow: its coefficient uses eos.c0, which EOS 'gamma_law' does not "
           "have"),
    # more steps than the compiled loop's int32 counter holds (c0 = 1e8 on the dam break
    # printed 634,108,782 steps per frame and ran on without a word)
    ("too-many-steps", S("time.dt=1e-12"), None,
     "{scene}: time.dt: dt = 1e-12 gives 1e+10 steps to t_end = 0.01, more than "
     "2,147,483,647"),
    # constant h above the cut-off's h_max: `run` refused it, `info` printed the scene
    ("h-above-h-max", S('sph.smoothing="constant"', "sph.h_max_factor=0.5"), None,
     "{scene}: sph.h_max_factor: h_factor 2 gives h = 0.1, above the h_max 0.05 the "
     "neighbour cut-off was built for (h_factor <= 1)"),
    # a second fluid block a quarter spacing off the first: not coincident, but twice the
    # mass where they overlap (accepted before; continuity density never noticed)
    ("overlapping-blocks", [], ("[time]", SECOND_BLOCK.replace("lo = [0.0]", "lo = [0.0125]")
                                .replace("hi = [0.5]", "hi = [0.5125]") + "\n[time]"),
     "{scene}: block[1]: fluid blocks 0 and 1 overlap: particles closer than half the "
     "finest fluid spacing (0.025) near"),
    # an [eos] constant the EOS never reads (the gamma-law step reads gamma only)
    ("eos-constant-unused", S("eos.c0=3.0"), None,
     "{scene}: eos.c0: EOS 'gamma_law' does not use c0 (it reads gamma): it would have no "
     "effect"),
    # float32 resolves |x| = 1e6 to 0.0625, more than the lattice spacing 0.05: the run
    # merged particles and finished without a word
    ("float32-far-from-origin",
     S('scene.dtype="float32"', "domain.lo=[1000000.0]", "domain.hi=[1000001.0]",
       "block.0.lo=[1000000.0]", "block.0.hi=[1000001.0]"), None,
     "{scene}: domain: coordinates up to 1e+06 are resolved to 0.0625 in float32, more "
     "than 0.01 of the finest particle spacing 0.05"),
    # settings that were accepted and did nothing (user audit, 12-18)
    ("cfl-beside-dt", S("time.dt=1e-4", "time.cfl=0.5"), None,
     "{scene}: time.cfl: cfl scales the automatic time step (dt = cfl x the smallest "
     "limit); with dt = 0.0001 given it has no effect"),
    ("adapt-dt-beside-dt", S("time.dt=1e-4", "time.adapt_dt=true"), None,
     "{scene}: time.adapt_dt: adapt_dt lowers the automatic time step where the flow's "
     "limit falls below it; with dt = 0.0001 given the run keeps it"),
    ("adapt-dt-not-bool", S("time.adapt_dt=1"), None, "{scene}: time.adapt_dt: expected"),
    # 12-22 probe: a second argument of a one-argument function was NumPy's out= (it
    # overwrote the coordinates: particles moved, exit 0); big powers hung or overflowed
    ("expr-out-argument", S('block.0.density="1+0*sqrt(x, x)"'), None,
     "{scene}: block[0].density: sqrt() takes 1 argument(s), got 2"),
    ("expr-where-arity", S('block.0.density="where(x < 0.5, 1.0)"'), None,
     "{scene}: block[0].density: where() takes 3 argument(s), got 2"),
    ("expr-huge-power", S('block.0.density="10**10**10"'), None,
     "{scene}: block[0].density: cannot evaluate '10**10**10'"),
    ("expr-string-constant", S("""block.0.density="sin('a')" """.strip()), None,
     "{scene}: block[0].density: 'a' is not a number"),
    ("block-negative-index", S("block.-1.dx=0.01"), None,
     "{scene}: block.-1.dx: no block '-1' (blocks: 0 to 0"),
    ("gravity-nan", S("effects.gravity=[nan]"), None,
     "{scene}: effects.gravity: entry 0 must be finite, got nan"),
    ("density-beyond-float32", S('scene.dtype="float32"', "block.0.density=1e39"), None,
     "{scene}: block: initial density up to 1e+39 is beyond float32"),
    ("block-too-many-particles", S("block.0.dx=1e-300"), None,
     "{scene}: block[0].dx: the box [0.0]..[1.0] at dx = 1e-300 would hold 1e+300 particles, more than 1e+08"),
    # grad-h has its own momentum form: the product form was silently replaced by it
    ("grad-h-product-form", S("sph.grad_h=true", 'sph.pressure_gradient="over_rho_product"'),
     None, "{scene}: sph.pressure_gradient: grad-h terms have their own pressure gradient"),
    ("newton-without-grad-h", S("sph.newton_iterations=3"), None,
     "{scene}: sph.newton_iterations: only the grad-h terms iterate"),
    ("repulsion-without-repulsive-walls", S("repulsion.D=1.0"), None,
     "{scene}: repulsion.D: the [repulsion] constants are for repulsive walls"),
    ("sides-on-a-box-wall", [], ("[time]", WALL_FRAME.replace('"frame"', '"box"')
                                 .replace("lo = [0.0]", "lo = [-0.15]")
                                 .replace("hi = [1.0]", "hi = [0.0]") + "\n[time]"),
     "{scene}: block[1].sides: sides are for shape = 'frame' or 'surface'"),
    ("output-every-tiny", S("time.output_every=1e-9"), None,  # 10 million frames ran
     "{scene}: time.output_every: 1e-09 gives 1e+07 frames to t_end = 0.01, more than "
     "1,000,000: every frame is written to the output file; raise output_every"),
    ("layers-on-a-fluid-block", S("block.0.layers=3"), None,  # said "unknown key"
     "{scene}: block[0].layers: layers are for shape = 'frame' walls (rows of dummy "
     "particles around lo..hi); this block is a 'box' of fluid"),
    ("argument-type", ["--t-end", "abc"], None,
     "jaxsph: error: run: argument --t-end: invalid float value: 'abc' (see jaxsph run "
     "--help)"),
]
# the lead's wall rows (unknown boundary type, particles inside walls) and the
# reference-CSV rows join this table with those features


def _scene(tmp_path, edit):
    text = BASE
    if edit is not None:
        old, new = edit
        assert old in text, old
        text = text.replace(old, new, 1)
    path = tmp_path / "scene.toml"
    path.write_text(text)
    return str(path)


def _one_error_line(capsys, rc):
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("jaxsph: error: "), err
    return lines[0]


def test_table_is_large_enough():
    assert len(ROWS) >= 25
    assert len({r[0] for r in ROWS}) == len(ROWS)


@pytest.mark.parametrize("extra,edit,message", [r[1:] for r in ROWS], ids=[r[0] for r in ROWS])
def test_bad_scene(tmp_path, capsys, extra, edit, message):
    scene = _scene(tmp_path, edit)
    cmd = "info" if not extra[:1] == ["--t-end"] else "run"
    rc = main([cmd, scene, *extra] + (["--out", str(tmp_path / "o.h5")] if cmd == "run" else []))
    line = _one_error_line(capsys, rc)
    assert message.format(scene=scene) in line


def test_missing_scene_file(tmp_path, capsys):
    missing = str(tmp_path / "nope.toml")
    line = _one_error_line(capsys, main(["info", missing]))
    assert line == f"jaxsph: error: {missing}: no such scene file"


def test_scene_file_is_a_directory(tmp_path, capsys):
    line = _one_error_line(capsys, main(["info", str(tmp_path)]))
    assert line.startswith(f"jaxsph: error: {tmp_path}: cannot read scene file: ")


def test_output_in_missing_directory(tmp_path, capsys):
    out = str(tmp_path / "no" / "dir" / "x.h5")
    line = _one_error_line(capsys, main(["run", _scene(tmp_path, None), "--out", out]))
    assert line == (f"jaxsph: error: {out}: cannot write output: directory "
                    f"{tmp_path / 'no' / 'dir'} does not exist")


def test_output_that_cannot_be_created(tmp_path, capsys):
    # /proc refuses new files even for root (a chmod'ed directory does not stop root)
    line = _one_error_line(capsys, main(["run", _scene(tmp_path, None), "--out",
                                         "/proc/jaxsph_test.h5"]))
    assert line.startswith("jaxsph: error: /proc/jaxsph_test.h5: cannot write output: ")


def test_output_under_another_formats_name(tmp_path, capsys):
    """jaxsph run writes HDF5: under 'x.json' (it did) a reader of the name is misled."""
    out = tmp_path / "x.json"
    line = _one_error_line(capsys, main(["run", _scene(tmp_path, None), "--out", str(out)]))
    assert line == (f"jaxsph: error: {out}: this output is written as HDF5: give a file name "
                    "ending in .h5 or .hdf5")
    assert not out.exists()


def test_output_is_a_directory(tmp_path, capsys):
    line = _one_error_line(capsys, main(["run", _scene(tmp_path, None), "--out",
                                         str(tmp_path)]))
    assert line == f"jaxsph: error: {tmp_path}: cannot write output: it is a directory"


def test_existing_output_refused_unless_overwrite(tmp_path, capsys):
    out = tmp_path / "x.h5"
    out.write_bytes(b"keep me")
    scene = _scene(tmp_path, None)
    line = _one_error_line(capsys, main(["run", scene, "--out", str(out)]))
    assert line == f"jaxsph: error: {out}: output file exists; pass --overwrite to replace it"
    assert out.read_bytes() == b"keep me"
    # (the free ends of the tiny gas expand: give h room to grow)
    assert main(["run", scene, "--out", str(out), "--overwrite", "--quiet",
                 "--set", "sph.h_max_factor=3.0"]) == 0
    assert out.read_bytes() != b"keep me"


@pytest.mark.parametrize("extra,edit,message", [
    (S('sph.kernel="cubc"'), None, "sph.kernel: unknown value 'cubc'"),
    ([], ('name = "tiny"', "name = "), "not valid TOML: Invalid value (at line 2, column 8)"),
    (["--t-end", "abc"], None, "argument --t-end: invalid float value: 'abc'"),
], ids=["name", "toml", "argument"])
def test_subprocess_exit_status_and_no_traceback(tmp_path, extra, edit, message):
    scene = _scene(tmp_path, edit)
    r = subprocess.run([sys.executable, "-m", "jaxsph.cli", "run", scene, *extra],
                       capture_output=True, text=True, cwd=ROOT,
                       env={**os.environ, "PYTHONPATH": ROOT})
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("jaxsph: error: ") and message in lines[0]


@pytest.mark.parametrize("gravity,have", [("[0.0, -98.1]", "gravity [0.0, -98.1]"),
                                          ("[0.0, 9.81]", "gravity [0.0, 9.81]"),
                                          (None, "no gravity")])
def test_a_hydrostatic_block_needs_the_gravity_it_balances(tmp_path, capsys, gravity, have):
    """The tank's profile p = rho0 g (H - y) with g = 9.81: 10x gravity, gravity upwards or
    none were accepted and started the water out of balance."""
    path = os.path.join(ROOT, "cases", "hydrostatic_tank_2d.toml")
    text = open(path).read()
    assert "gravity = [0.0, -9.81]" in text
    scene = tmp_path / "tank.toml"
    text = text.replace("gravity = [0.0, -9.81]",
                        "" if gravity is None else f"gravity = {gravity}")
    if gravity is None:  # c0's depth rule needs gravity (refused on its own)
        text = re.sub(r"\nc0 = [^\n]*", "\nc0 = 10.0", text)
    scene.write_text(text)
    line = _one_error_line(capsys, main(["info", str(scene)]))
    assert (f"{scene}: block[0].hydrostatic.g: the profile is in balance with gravity "
            f"[0.0, -9.81] (g = 9.81 down the last axis), but [effects] has {have}") in line
    assert main(["info", path]) == 0  # the case as it is


@pytest.mark.parametrize("key", ["pressure", "energy"])
def test_a_pressure_or_energy_without_an_energy_eos_is_refused(capsys, key):
    """Poiseuille (linear EOS, p = c0^2 rho): a block's pressure or energy was dropped
    without a word; the density sets p."""
    path = os.path.join(ROOT, "cases", "poiseuille_2d.toml")
    line = _one_error_line(capsys, main(["info", path, "--set", f"block.0.{key}=99.0"]))
    assert (f"{path}: block[0].{key}: EOS 'linear' has no internal energy and sets p from "
            f"the density") in line


TG = os.path.join(ROOT, "cases", "taylor_green_2d.toml")
TANK = os.path.join(ROOT, "cases", "hydrostatic_tank_2d.toml")


@pytest.mark.parametrize("case,sets,message", [
    # inf in float32: the run started with NaN pressures, a limit dropped out of dt
    (TG, ["eos.c0=1e39"], "eos.c0: c0 = 1e+39 is beyond float32"),
    (TG, ["effects.physical_viscosity.mu=1e39"],
     "effects.physical_viscosity.mu: mu = 1e+39 is beyond float32"),
    # 0 in float32: the run went on with c0 = 0, which the scene file refuses as given
    (TG, ["eos.c0=1e-50"], "eos.c0: c0 = 1e-50 is below float32's smallest normal number "
                           "1.175e-38"),
    # a typo for 'right': the tank lost its right wall without a word
    (TANK, ['block.1.sides=["left", "left", "bottom"]'], "block[1].sides: side 'left' is "
                                                        "given twice"),
    # no particle under the surface: rho0 everywhere, no hydrostatic balance
    (TANK, ["block.0.hydrostatic.surface=-1.0"],
     "block[0].hydrostatic.surface: -1 is below the block's lowest particle"),
    # wall blocks past the particle bound gave a traceback (frame) or numpy's memory
    # error (surface); a box block said it in one line
    (TANK, ["block.tank.dx=1e-6", "block.water.dx=1e-3"],
     "block[1].dx: the frame around [0.0, 0.0]..[0.1, 0.13] (3 layers at dx = 1e-06) is "
     "cut from a lattice of 1.3e+10 particles, more than 1e+08"),
    (TANK, ["block.tank.layers=1000000"],
     "block[1].layers: the frame around [0.0, 0.0]..[0.1, 0.13] (1000000 layers at "
     "dx = 0.005) is cut from a lattice of 4e+12 particles, more than 1e+08"),
    (TANK, ['block.tank.shape="surface"', "block.tank.dx=1e-12", "--unset",
            "block.tank.layers"],
     "block[1].dx: the surface of [0.0, 0.0]..[0.1, 0.13] at dx = 1e-12 would hold "
     "3.6e+11 particles, more than 1e+08"),
])
def test_constants_and_walls_that_ran_as_nonsense(capsys, case, sets, message):
    args = []
    for s in sets:  # "--unset" passes the next item as it is
        args += [s] if s == "--unset" or (args and args[-1] == "--unset") else ["--set", s]
    rc = main(["info", case, *args])
    assert message in _one_error_line(capsys, rc)


def test_sweep_values_beyond_the_scenes_dtype(tmp_path, capsys):
    """A member's c0 of 1e39 was inf in the float32 run (a ZeroDivisionError in the dt
    plan before the check); refused with the scene file's phrase, before any run."""
    rc = main(["sweep", TG, "--set", "block.0.dx=0.1", "--param", "c0=10,1e39,3e39",
               "--out", str(tmp_path / "never.h5")])
    assert ("--param c0: 3e+39 is beyond float32 (largest 3.403e+38); set scene.dtype = "
            "'float64'") in _one_error_line(capsys, rc)
    assert not (tmp_path / "never.h5").exists()
    # and 1e-50, which is 0 in float32: that member ran as 'ok' with c0 = 0
    rc = main(["sweep", TG, "--set", "block.0.dx=0.1", "--param", "c0=1e-50,10",
               "--out", str(tmp_path / "never.h5")])
    assert ("--param c0: 1e-50 is below float32's smallest normal number 1.175e-38; set "
            "scene.dtype = 'float64'") in _one_error_line(capsys, rc)


def test_outputs_refused_before_the_run(tmp_path, capsys):
    """--out "" wrote the default name; an .xdmf sidecar that cannot be written failed
    after the frames were (the .h5 left behind refused the next try); a missing file to
    resume was 'not a jaxsph output file'."""
    run = ["run", TG, "--set", "block.0.dx=0.1", "--t-end", "0.01", "--quiet"]
    assert "--out: give a file name" in _one_error_line(capsys, main(run + ["--out", ""]))
    (tmp_path / "o.xdmf").mkdir()
    line = _one_error_line(capsys, main(run + ["--out", str(tmp_path / "o.h5")]))
    assert "its .xdmf file" in line and "is a directory" in line
    assert not (tmp_path / "o.h5").exists()
    line = _one_error_line(capsys, main(run + ["--resume", str(tmp_path / "none.h5")]))
    assert "cannot resume: no such file" in line
    sweep = ["sweep", TG, "--set", "block.0.dx=0.1", "--param", "mu=0.01,0.02", "--out", ""]
    assert "--out: give a file name" in _one_error_line(capsys, main(sweep))


def test_ctrl_c_while_jax_loads_is_one_line_and_status_130():
    """The console script (jaxsph._entry) loads JAX with SIGINT recorded: a Ctrl-C then
    printed a traceback through jaxsph/__init__ -> jax, or landed in one of JAX's gc
    callbacks, was ignored, and the command ran on with status 0."""
    import signal
    import time
    code = "import sys; sys.argv = ['jaxsph', 'info', sys.argv[1]]; " \
           "from jaxsph._entry import entry; entry()"
    # the console script's entry, and ``python -m jaxsph`` (jaxsph/__main__.py)
    for delay, cmd in ((0.3, ["-c", code]), (0.8, ["-c", code]), (0.5, ["-m", "jaxsph", "info"])):
        p = subprocess.Popen([sys.executable, *cmd, TG], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, cwd=ROOT,
                             env={**os.environ, "PYTHONPATH": ROOT})
        time.sleep(delay)
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=120)
        assert p.returncode == 130 and err.strip().splitlines() == [
            "jaxsph: interrupted (SIGINT)"], (delay, p.returncode, err)
        assert out == ""


@pytest.mark.parametrize("override,message", [
    # both said 'cannot set a whole block'; an entry of a string vector gave a TypeError
    ("block.0.velocity.0=1", "'velocity' is a value (a list): set it whole"),
    ("block.0.velocity.0.x=1", "'velocity' is a value (a list): set it whole"),
    ("block.dx=0.1", "name the block: block.0.dx (its index) or block.NAME.dx"),
    ("block.0=5", "block.0: cannot set a whole block"),
])
def test_set_paths_that_are_not_keys_say_why(capsys, override, message):
    assert message in _one_error_line(capsys, main(["info", TG, "--set", override]))


def _tg_small():
    from jaxsph.scene import load
    return load(TG, ["block.0.dx=0.1"], t_end=0.02)


@pytest.mark.parametrize("what,message", [
    ("dt", "params.dt = 0.00444444455 differs from t_frame / steps_per_frame"),
    ("spf", "steps_per_frame = 7 is not a multiple of cfg.rebuild_every = 5"),
    ("density", "Config.density = 'sph'; choose one of continuity"),
    ("diffusion_form", "Config.diffusion_form = 'antuono'; choose one of fourtakas, molteni"),
    ("continuity", "Config.density = 'continuity' integrates d rho/dt: add 'continuity'"),
    ("wall_pressure", "Config.walls[0].pressure = 'adamy'; choose one of evolved, adami"),
    ("wall_volume", "Config.walls[0].volume = 'cell' is for dummy walls with pressure = "
                    "'adami', not dummy / evolved"),
    ("grad_h_constant", "Config.grad_h needs smoothing = 'variable' and density = "
                        "'summation'"),
    ("grad_h_product", "Config.grad_h has its own pressure gradient"),
    ("energy_no_pressure", "Config.effects has 'energy' without 'pressure'"),
    ("lo_list", "Config.lo must be a tuple"),
    ("hi_below_lo", "Config.hi (-1.0, -1.0) must be above Config.lo"),
    ("v_3d", "State.v has shape (100, 3); expected (100, 2)"),
    ("float64", "State.x is float32, but Config.dtype is 'float64'"),
])
def test_a_simulation_refuses_inputs_that_do_not_fit(what, message):
    """User testing (12-24): each of these ran (a dt of 2x reported times at half the
    motion, a misspelt density froze rho, a 3D v in 2D) or failed deep inside."""
    import dataclasses

    import jax.numpy as jnp

    from jaxsph.simulate import Simulation
    sc = _tg_small()
    cfg, state, params, spf = sc.cfg, sc.state, sc.params, sc.steps_per_frame
    if what == "dt":
        params = dataclasses.replace(params, dt=jnp.asarray(2 * float(params.dt), jnp.float32))
    elif what == "spf":
        cfg, spf = cfg.replace(rebuild_every=5), 7
    elif what == "density":
        cfg = cfg.replace(density="sph")
    elif what == "diffusion_form":
        cfg = cfg.replace(diffusion_form="antuono")
    elif what == "continuity":
        cfg = cfg.replace(effects=tuple(e for e in cfg.effects if e != "continuity"))
    elif what in ("wall_pressure", "wall_volume"):  # a wall model built by hand
        from jaxsph.walls import WallModel
        model = (WallModel("dummy", "adamy") if what == "wall_pressure"
                 else WallModel("dummy", "evolved", volume="cell"))
        cfg = cfg.replace(has_walls=True, walls=(model,))
    elif what == "grad_h_constant":  # IndexError deep in the Newton solve before
        cfg = cfg.replace(grad_h=True, density="summation",
                          effects=tuple(e for e in cfg.effects if e != "continuity"))
    elif what == "grad_h_product":  # ran the grad-h form instead
        cfg = cfg.replace(grad_h=True, smoothing="variable", density="summation",
                          pressure_gradient="over_rho_product",
                          effects=tuple(e for e in cfg.effects if e != "continuity"))
    elif what == "energy_no_pressure":
        cfg = cfg.replace(effects=tuple(e for e in cfg.effects if e != "pressure")
                          + ("energy",))
    elif what == "lo_list":
        cfg = cfg.replace(lo=list(cfg.lo))
    elif what == "hi_below_lo":
        cfg = cfg.replace(hi=(-1.0, -1.0))
    elif what == "v_3d":
        state = dataclasses.replace(state, v=jnp.zeros((sc.n_particles, 3), jnp.float32))
    elif what == "float64":
        cfg = cfg.replace(dtype="float64")
    with pytest.raises(ValueError, match=re.escape(message)):
        Simulation(cfg, state, params, t_frame=sc.t_frame, n_frames=sc.n_frames,
                   steps_per_frame=spf, log=lambda m: None).run()


def test_a_rollout_refuses_a_state_that_does_not_fit():
    """make_rollout (the pure, differentiable run) ran a 3D velocity in 2D, or a float32
    state under a float64 Config, where a Simulation refuses both."""
    import dataclasses

    import jax.numpy as jnp

    from jaxsph import neighbours
    from jaxsph.simulate import make_rollout
    sc = _tg_small()
    search = neighbours.make(sc.cfg, warn=False)
    nbrs = search.allocate(sc.state.x)
    roll = make_rollout(sc.cfg, search, sc.cfg.rebuild_every, checkpoint="none")
    v3 = dataclasses.replace(sc.state, v=jnp.zeros((sc.n_particles, 3), jnp.float32))
    with pytest.raises(ValueError, match=re.escape("State.v has shape (100, 3); expected "
                                                   "(100, 2)")):
        roll(v3, sc.params, nbrs)
    cfg64 = sc.cfg.replace(dtype="float64")
    roll64 = make_rollout(cfg64, neighbours.make(cfg64, warn=False), cfg64.rebuild_every)
    with pytest.raises(ValueError, match="State.x is float32, but Config.dtype is 'float64'"):
        roll64(sc.state, sc.params, nbrs)


def test_params_refuse_a_gravity_of_another_dimension_and_integer_types():
    import jax.numpy as jnp

    from jaxsph.state import Params
    for g in (-9.81, [-9.81], [0.0, 0.0, -9.81]):  # a scalar pulled along the diagonal
        with pytest.raises(ValueError, match=r"gravity has shape \(d,\) = \(2,\) in 2D"):
            Params.create(2, gravity=g)
    with pytest.raises(TypeError, match="floating-point constants, not int32"):
        Params.create(2, jnp.int32)  # dt and phi_factor became 0


def test_params_replace_keeps_each_leafs_dtype_and_compiles_nothing_new():
    """dataclasses.replace(p, mu=0.04) stored a weakly typed Python float: every program
    taking the Params compiled once more.  Params.replace casts to the leaf's dtype and
    refuses other shapes and unknown names."""
    import logging

    import jax
    import jax.numpy as jnp

    from jaxsph.state import Params
    p = Params.create(2, jnp.float32, mu=0.01)
    f = jax.jit(lambda q: q.mu * q.c0 + q.gravity[1])
    f(p)
    q = p.replace(mu=0.04, gravity=[0.0, -9.81])
    assert q.mu.dtype == q.gravity.dtype == jnp.float32 and not q.mu.weak_type
    seen = []
    handler = logging.Handler()
    handler.emit = lambda r: seen.append(r.getMessage())
    logging.getLogger("jax").addHandler(handler)
    try:
        with jax.log_compiles():
            assert float(f(q)) == pytest.approx(0.04 - 9.81, rel=1e-6)
    finally:
        logging.getLogger("jax").removeHandler(handler)
    assert not [m for m in seen if "Compiling" in m and "lambda" in m], seen
    with pytest.raises(ValueError, match=r"gravity has shape \(2,\), got shape \(\)"):
        p.replace(gravity=-9.81)
    with pytest.raises(TypeError, match=r"unknown parameters \['visc'\]"):
        p.replace(visc=1.0)


def test_a_simulation_checkpoint_resumes_bit_for_bit():
    """checkpoint() had no 'step' (its docstring promised it): resume=checkpoint() failed
    with a KeyError."""
    import numpy as np

    from jaxsph.simulate import Simulation
    sc = _tg_small()
    kw = dict(t_frame=sc.t_frame, steps_per_frame=sc.steps_per_frame, log=lambda m: None)
    straight = Simulation(sc.cfg, sc.state, sc.params, n_frames=2, **kw).run()
    first = Simulation(sc.cfg, sc.state, sc.params, n_frames=1, **kw)
    first.run()
    ck = first.checkpoint()
    assert ck["step"] == sc.steps_per_frame
    resumed = Simulation(sc.cfg, first.carry.state, sc.params, n_frames=1, resume=ck,
                         step0=ck["step"], **kw).run()
    np.testing.assert_array_equal(np.asarray(resumed.x), np.asarray(straight.x))


DAM = os.path.join(ROOT, "cases", "dam_break_2d.toml")
TANK = os.path.join(ROOT, "cases", "hydrostatic_tank_2d.toml")


@pytest.mark.parametrize("argv,message", [
    # a file's key beside a given one with no effect: the refusal names the --unset
    (["info", DAM, "--set", "time.dt=5e-5"],
     "time.cfl: cfl scales the automatic time step (dt = cfl x the smallest limit); with "
     "dt = 5e-05 given it has no effect: drop one of the two (from the command line: "
     "--unset time.cfl)"),
    (["info", DAM, "--unset", "time.nothing"],
     "time.nothing: nothing to unset: the scene has no such key"),
    (["info", DAM, "--unset", "time.cfl=1"], "--unset expects section.key (no value)"),
    (["info", DAM, "--t-end", "0.1", "--set", "time.t_end=0.2"],
     "--t-end and --set time.t_end both give the run's length: give one of them"),
    ([], "jaxsph: error: the following arguments are required: {run,info,calibrate,sweep} "
         "(see jaxsph --help)"),
    (["info"], "jaxsph: error: info: the following arguments are required: scene (see "
               "jaxsph info --help)"),
    (["info", DAM, "--set", "sph.kernel=quintic", "spline"],
     "jaxsph: error: info: unrecognized arguments: spline (a --set value with spaces needs "
     "quotes: --set 'KEY=VALUE') (see jaxsph info --help)"),
    # no quoting hint for a mistyped option beside a --set
    (["info", DAM, "--set", "time.t_end=0.1", "--ovewrite"],
     "jaxsph: error: info: unrecognized arguments: --ovewrite (see jaxsph info --help)"),
    (["info", DAM, "--unset", "time"], "--unset expects section.key (no value), got 'time'"),
    (["info", os.path.join(ROOT, "cases", "calibrate_sod_twin.toml")],
     "case: unknown section in a scene file: this looks like a calibration file; run it "
     "with jaxsph calibrate"),
], ids=["unset-hint", "unset-missing", "unset-value", "t-end-twice", "no-command",
        "no-scene", "unquoted-set", "mistyped-option", "unset-table", "calibration-file"])
def test_command_line_mistakes_get_one_line_that_says_what_to_do(capsys, argv, message):
    """User walk-through (12-24): --set could not remove a key (so '--set time.dt=...'
    was refused on 13 of 16 case files, with advice the command line could not follow);
    --t-end silently beat --set time.t_end; usage errors read 'jaxsph: error: jaxsph:
    ... cmd'; a calibration file run as a scene said only 'unknown section'."""
    assert message in _one_error_line(capsys, main(argv))


def test_unset_then_set_replaces_a_files_key(capsys):
    """--unset time.cfl --set time.dt=5e-5: the run takes the given dt (the file's cfl
    excluded it)."""
    assert main(["info", DAM, "--unset", "time.cfl", "--set", "time.dt=5e-5"]) == 0
    out = capsys.readouterr().out
    assert "dt 5e-05" in out, out


def test_info_says_whose_velocity_a_zero_wall_velocity_is(capsys):
    """wall_velocity = 'zero' is the model (the wall's own velocity in the viscous term),
    not the wall's speed: info printed 'velocity zero' for a moving wall."""
    assert main(["info", TANK, "--set", "block.tank.velocity=[1.0, 0.0]"]) == 0
    assert "velocity zero (its own, [1.0, 0.0])" in capsys.readouterr().out
    assert main(["info", TANK]) == 0
    assert "velocity zero (its own, at rest)" in capsys.readouterr().out
    # blocks of one model share a line: each velocity (the cavity's walls and its lid)
    cavity = os.path.join(ROOT, "cases", "lid_driven_cavity_2d.toml")
    assert main(["info", cavity, "--unset", "block.walls.wall_velocity", "--unset",
                 "block.lid.wall_velocity"]) == 0
    assert "velocity zero (its own, [0.0, 0.0], [1.0, 0.0])" in capsys.readouterr().out


def test_a_simulation_checks_its_dt_before_compiling():
    """params.dt off t_frame / steps_per_frame is refused by the constructor (it was
    refused by run(), after seconds of neighbour allocation and compilation)."""
    import dataclasses

    import jax.numpy as jnp

    from jaxsph.simulate import Simulation
    sc = _tg_small()
    params = dataclasses.replace(sc.params, dt=jnp.asarray(2 * float(sc.params.dt),
                                                           jnp.float32))
    with pytest.raises(ValueError, match="differs from t_frame / steps_per_frame"):
        Simulation(sc.cfg, sc.state, params, t_frame=sc.t_frame, n_frames=sc.n_frames,
                   steps_per_frame=sc.steps_per_frame, log=lambda m: None)


@pytest.mark.parametrize("error,asked", [
    ("RESOURCE_EXHAUSTED: Out of memory allocating 37849551696 bytes.",
     " (35.3 GiB in one allocation)"),
    ("RESOURCE_EXHAUSTED: Out of memory while trying to allocate 37849551696 bytes.",
     " (35.3 GiB in one allocation)"),  # XLA's GPU allocator
    ("RESOURCE_EXHAUSTED: Failed to allocate request for 35.25GiB (37849551696B) on device "
     "ordinal 0", " (35.25 GiB in one allocation)"),
    ("numpy", " (3.2 GiB in one allocation)"),
])
def test_out_of_memory_is_one_line(capsys, monkeypatch, error, asked):
    """A scene too large for the memory (a user's fine 3D dam break: 37.8 GB asked for by
    the neighbour list in the scene's load) ended in JAX's traceback, exit 1, even from
    ``jaxsph info``.  The errors are raised here as XLA and numpy raise them."""
    import jax
    import jaxsph.scene
    exc = (jax.errors.JaxRuntimeError(error) if error != "numpy" else
           MemoryError("Unable to allocate 3.2 GiB for an array with shape (1000, 1000)"))

    def load(*a, **k):
        raise exc
    monkeypatch.setattr(jaxsph.scene, "load", load)
    rc = main(["info", TG])
    assert _one_error_line(capsys, rc) == (
        f"jaxsph: error: out of memory{asked}: the scene is too large for the memory of "
        f"this machine (or its accelerator); a coarser dx (fewer particles), fewer members "
        f"or a smaller --member-batch for a sweep, or more memory")
    monkeypatch.setattr(jaxsph.scene, "load",
                        lambda *a, **k: (_ for _ in ()).throw(RuntimeError("other")))
    with pytest.raises(RuntimeError, match="other"):  # any other error is not hidden
        main(["info", TG])
