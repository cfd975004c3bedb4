"""Walls bounding the last axis (cdsim/walls.py, cdsim/core/walls.py): one grain on a flat wall against the
rigid-body laws (restitution, the stick/slip threshold on an incline, rolling at 2/3 v0 and 5/7 v0), the force
balance of a layer under gravity and under an imposed wall stress, resume, and bad input."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from helpers import case_dict

from cdsim.config import CaseError, case_from_dict
from cdsim.control import CellControl
from cdsim.initial import state_from_arrays
from cdsim.run import run_case
from cdsim.step import Stepper
from cdsim.walls import WallControl, WallState

G = 9.81


def wall_case(dim, stage_walls=None, gravity=None, mu=0.5, e_n=0.0, dt=1e-3, mu_wall=None, **sections):
    """A case with walls bounding the last axis, one mono grain of radius 0.5, every periodic component fixed."""
    if dim == 2:
        control = {"xx": {"strain_rate": 0.0}}
        h = [[10.0, 0.0], [0.0, 10.0]]
    else:
        control = {c: {"strain_rate": 0.0} for c in ("xx", "yy", "xy")}
        h = (10.0 * np.eye(3)).tolist()
    stage = {"until": {"steps": 1}, "control": control}
    if stage_walls is not None:
        stage["walls"] = stage_walls
    d = case_dict(simulation={"dimension": dim, "dt": dt, "seed": 1, **({"gravity": gravity} if gravity else {})},
                  particles={"count": 2, "density": 1.0, "radius": {"distribution": "mono", "value": 0.5}},
                  contact={"friction": mu, "restitution_normal": e_n}, cell={"h": h},
                  walls={} if mu_wall is None else {"friction": mu_wall}, stages=[stage], **sections)
    return case_from_dict(d)


def one_grain(case, y, v=None, w=None, gap=5.0, box=10.0):
    """A state with one grain (radius 0.5, density 1) at height y above the bottom wall of a layer of the given
    gap, centred in a box of height box along the bounded axis; walls at rest, infinitely heavy."""
    dim = case.dim
    h = np.diag([10.0] * (dim - 1) + [box])
    lo = 0.5 * (box - gap)
    x = np.full(dim, 3.0)
    x[-1] = lo + y
    st = state_from_arrays(x[None, :], [0.5], h, 1.0,
                           velocities=None if v is None else np.array(v, float)[None, :],
                           angular_velocities=None if w is None else np.array(w, float)[None, :])
    st.walls = WallState(pos=np.array([lo, lo + gap]), vel=np.zeros((2, dim)), disp=np.zeros((2, dim)),
                         P=np.zeros((1, 2, dim)), mass=1.0)
    return st


def stepper(case, st):
    stp = Stepper(case, st)
    stp.set_stage(CellControl.from_stage(case.stages[0], case.dim, 1.0, 1e12), case.simulation.dt,
                  WallControl.from_stage(case.stages[0], case.dim))
    return stp


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("e_n", [0.0, 0.5, 1.0])
@pytest.mark.parametrize("wall", [0, 1])
def test_restitution_on_a_flat_wall(dim, e_n, wall):
    """A grain touching a fixed wall and moving into it at v0 leaves at -e_n v0 (Newton's law on the formal
    velocities, seed eqs. 4-5), in one step, exactly; no spin without a tangential velocity."""
    case = wall_case(dim, e_n=e_n, mu=0.5)
    v0 = np.zeros(dim)
    v0[-1] = -2.0 if wall == 0 else 2.0
    st = one_grain(case, 0.5 if wall == 0 else 4.5, v=v0)
    stepper(case, st).step(st)
    np.testing.assert_allclose(st.v[0], -e_n * v0, rtol=1e-13, atol=1e-15)
    assert np.all(st.w == 0.0)


@pytest.mark.parametrize("dim", [2, 3])
def test_rolling_on_a_wall(dim):
    """A grain sliding on the bottom wall under gravity (v0 along a tangent, no spin) ends rolling at
    v0 / (1 + m r^2 / I): 2/3 v0 for a disk, 5/7 v0 for a sphere, exactly, and keeps rolling at that speed."""
    g = [0.0] * (dim - 1) + [-G]
    case = wall_case(dim, gravity=g, mu=0.3, dt=1e-3)
    direction = np.zeros(dim)
    direction[0] = 0.6
    if dim == 3:
        direction[1] = 0.8
    v0 = 1.5
    st = one_grain(case, 0.5, v=v0 * direction)
    stp = stepper(case, st)
    # sliding lasts v0 (1 - f) / (mu g) with f = 2/3 or 5/7
    f = 2.0 / 3.0 if dim == 2 else 5.0 / 7.0
    steps = int(np.ceil(v0 * (1 - f) / (0.3 * G) / 1e-3)) + 20
    for _ in range(steps):
        stp.step(st)
    np.testing.assert_allclose(st.v[0, :-1], f * v0 * direction[:-1], rtol=1e-10)
    assert abs(st.v[0, -1]) < 1e-12
    # rolling without slip: the contact point is at rest, v_t = omega x r n
    r = 0.5
    if dim == 2:
        assert st.w[0, 2] * r == pytest.approx(-st.v[0, 0], rel=1e-10)   # disk rolling along +x spins clockwise
    else:
        contact_v = st.v[0] + np.cross(st.w[0], np.array([0.0, 0.0, -r]))
        np.testing.assert_allclose(contact_v, 0.0, atol=1e-10)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("mu_factor", [0.9, 1.1])
def test_stick_slip_threshold_on_an_incline(dim, mu_factor):
    """A grain at rest on the bottom wall with gravity tilted by theta: it rolls without slipping with the
    acceleration g sin(theta) / (1 + I/(m r^2)) when mu >= mu_c = tan(theta) / (1 + m r^2 / I) (disk: tan/3,
    sphere: 2/7 tan); below mu_c it slides with a = g (sin - mu cos). The tangential direction is arbitrary
    in 3D. Checked after 50 steps from rest, exactly."""
    theta = 0.4
    if dim == 2:
        t_dir = np.array([1.0, 0.0])
        k = 0.5
    else:
        t_dir = np.array([0.28, -0.96, 0.0])
        k = 0.4
    n_dir = np.zeros(dim)
    n_dir[-1] = -1.0
    g = G * (np.sin(theta) * t_dir + np.cos(theta) * n_dir)
    mu_c = np.tan(theta) / (1.0 + 1.0 / k)
    mu = mu_factor * mu_c
    case = wall_case(dim, gravity=g.tolist(), mu=mu, dt=1e-3)
    st = one_grain(case, 0.5)
    stp = stepper(case, st)
    steps = 50
    for _ in range(steps):
        stp.step(st)
    t = steps * 1e-3
    if mu_factor > 1:
        a = G * np.sin(theta) / (1.0 + k)
    else:
        a = G * (np.sin(theta) - mu * np.cos(theta))
    np.testing.assert_allclose(st.v[0], a * t * t_dir, rtol=1e-10, atol=1e-13)


@pytest.mark.parametrize("mu_wall", [0.0, 0.2])
def test_wall_friction_is_its_own(mu_wall):
    """walls.friction applies to grain-wall contacts (grain friction 0.9 here): a disk sliding on the wall
    decelerates at mu_wall g until it rolls; frictionless walls leave it sliding at v0 with no spin."""
    case = wall_case(2, gravity=[0.0, -G], mu=0.9, mu_wall=mu_wall, dt=1e-3)
    st = one_grain(case, 0.5, v=[1.0, 0.0])
    stp = stepper(case, st)
    for _ in range(10):
        stp.step(st)
    assert st.v[0, 0] == pytest.approx(1.0 - mu_wall * G * 10e-3, rel=1e-10)
    if mu_wall == 0.0:
        assert st.w[0, 2] == 0.0


def _layer_case(tmp_path, stages, gravity=None, count=60, h=((0.012, 0.0), (0.0, 0.03)), **extra):
    d = {
        "simulation": {"dimension": 2, "dt": 2e-4, "seed": 3, **({"gravity": gravity} if gravity else {})},
        "particles": {"count": count, "density": 2600.0,
                      "radius": {"distribution": "uniform", "min": 0.8e-3, "max": 1.2e-3}},
        "contact": {"friction": 0.4},
        "cell": {"h": [list(r) for r in h]},
        "walls": {},
        "solver": {"tolerance": 1e-6, "max_iterations": 5000},
        "output": {"log_every": 50, "checkpoint_every": 0},
        "stages": stages,
        **extra,
    }
    return case_from_dict(d)


def rough_layer(count, h, stages, seed, dim=2, tolerance=1e-2, gravity=None, contact=None, output=None, **solver):
    """A layer of disks (spheres) with radii uniform in [0.8, 1.2] mm between rough walls, the flow rule at
    `tolerance` and an overlap allowance of 3e-3 <d> (docs/walls.md, finding 2): the scene of the tests below."""
    sim = {"dimension": dim, "dt": 2e-4, "seed": seed}
    if gravity is not None:
        sim["gravity"] = gravity
    return {
        "simulation": sim,
        "particles": {"count": count, "density": 2600.0,
                      "radius": {"distribution": "uniform", "min": 0.8e-3, "max": 1.2e-3}},
        "contact": {"friction": 0.5, **(contact or {})},
        "cell": {"h": h},
        "walls": {"kind": "rough"},
        "solver": {"criterion": "flow", "tolerance": tolerance, "overlap_tolerance": 3e-3, **solver},
        "output": {"log_every": 10, "checkpoint_every": 0, **(output or {})},
        "stages": stages,
    }


def test_weight_on_the_bottom_wall(tmp_path):
    """A layer settled under gravity: the bottom wall carries the weight per unit length, sum m g / L_x, to the
    solver's tolerance; the top wall (above the grains) nothing; energy: the work of gravity equals the kinetic
    energy plus the dissipation."""
    case = _layer_case(tmp_path, [{"until": {"steps": 2500}, "control": {"xx": {"strain_rate": 0.0}}}],
                       gravity=[0.0, -G])
    res = run_case(case, tmp_path / "run")
    assert res.exit_code == 0, res.message
    log = pd.read_csv(tmp_path / "run" / "log.csv")
    last = log.iloc[-1]
    import h5py

    with h5py.File(tmp_path / "run" / "checkpoint.h5") as f:
        m = float(f["particles/mass"][:].sum())
    weight = m * G / 0.012
    assert last.wall_bottom_normal_stress == pytest.approx(weight, rel=1e-4)
    assert last.wall_top_normal_stress == 0.0
    assert last.kinetic_energy < 1e-9 * last.work_gravity
    balance = last.work_gravity - last.dissipation_friction - last.dissipation_inelastic - last.kinetic_energy
    assert abs(balance) < 1e-6 * last.work_gravity


def test_imposed_wall_stress_is_the_layer_stress(tmp_path):
    """The top wall under an imposed normal stress sigma compresses a gas between two walls (bottom fixed) with
    h_xx held: at equilibrium both walls carry sigma, the grains' mean stress sigma_yy over the layer
    (contacts with the walls included) equals it within 1 %, and so does sigma_yy of the core (the slabs
    more than 2 <d> from either wall, from the final snapshot's contact lines: cdsim/post/profiles.py)."""
    from cdsim.post.profiles import frame_profiles
    from cdsim.post.runfolder import RunFolder

    sigma = 1.0e4
    stages = [{"until": {"equilibrium": True, "max_steps": 20000},
               "control": {"xx": {"strain_rate": 0.0}},
               "walls": {"top": {"normal": {"stress": sigma}}}}]
    case = _layer_case(tmp_path, stages, solver={"tolerance": 1e-4, "max_iterations": 5000},
                       output={"log_every": 50, "checkpoint_every": 0, "snapshot_every": 100000})
    res = run_case(case, tmp_path / "run")
    assert res.exit_code == 0, res.message
    last = pd.read_csv(tmp_path / "run" / "log.csv").iloc[-1]
    assert last.wall_top_normal_stress == pytest.approx(sigma, rel=1e-2)
    assert last.wall_bottom_normal_stress == pytest.approx(sigma, rel=1e-2)
    assert last.stress_yy == pytest.approx(sigma, rel=1e-2)
    assert last.wall_gap < 0.03
    fr = RunFolder(tmp_path / "run").frame(-1)
    gap = float(fr["wall_position"][1] - fr["wall_position"][0])
    d_mean = 2.0e-3
    core = frame_profiles(fr, np.array([2 * d_mean, gap - 2 * d_mean]), 2600.0)
    assert core["sigma"][0, 1, 1] == pytest.approx(sigma, rel=1e-2)
    # cdsim analyze's contact stress of the snapshot: over the layer, the flat-wall contacts included
    from cdsim.post.analyze import contact_stress, frame_contacts

    cs = contact_stress(fr, frame_contacts(fr))
    assert cs["total"][1][1] == pytest.approx(last.stress_yy, rel=1e-3)


def test_checkpoint_round_trip_with_walls_is_bitwise(tmp_path):
    """A layer with a stress-controlled, sliding top wall under gravity: 150 steps, a checkpoint written and
    read back (walls: positions, velocities, displacements, warm starts), 150 more steps, equal bit for bit
    to 300 uninterrupted steps."""
    from cdsim.initial import initial_state
    from cdsim.io.checkpoint import load_state, save_state

    stages = [{"until": {"steps": 300}, "control": {"xx": {"strain_rate": 0.0}},
               "walls": {"top": {"normal": {"stress": 2.0e3}, "x": {"velocity": 0.01}}}}]
    case = _layer_case(tmp_path, stages, gravity=[0.0, -G])

    def run(st, steps):
        stp = Stepper(case, st)
        stp.set_stage(CellControl.from_stage(case.stages[0], 2, st.cell_mass, 1e12), case.simulation.dt,
                      WallControl.from_stage(case.stages[0], 2))
        for _ in range(steps):
            stp.step(st)
        return st

    a = run(initial_state(case), 300)
    b = run(initial_state(case), 150)
    save_state(b, tmp_path / "c.h5")
    b, _ = load_state(tmp_path / "c.h5")
    b = run(b, 150)
    assert a.walls.pos[1] < 0.03 + a.walls.pos[0]   # the top wall moved in
    for k in ("s", "v", "w"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
    for k in ("pos", "vel", "disp", "P"):
        np.testing.assert_array_equal(getattr(a.walls, k), getattr(b.walls, k))


@pytest.mark.parametrize("edit,key", [
    (lambda d: d["stages"][0]["control"].update(yy={"strain_rate": 0.0}), "stages.0.control.yy"),
    (lambda d: d["stages"][0]["control"].update(xy={"strain_rate": 0.1}), "stages.0.control.xy"),
    (lambda d: d["stages"][0].update(walls={"top": {"normal": {"velocity": 0.1, "stress": 1.0}}}),
     "stages.0.walls.top.normal"),
    (lambda d: d["stages"][0].update(walls={"top": {"y": {"velocity": 0.1}}}), "stages.0.walls.top.y"),
    (lambda d: d["simulation"].update(gravity=[0.0, -9.81, 0.0]), "simulation.gravity"),
    (lambda d: (d.pop("walls"), d["stages"][0]["control"].update(yy={"strain_rate": 0.0},
                                                                  xy={"strain_rate": 0.0})), "simulation.gravity"),
    (lambda d: d["cell"].update(h=[[0.012, 0.001], [0.0, 0.03]]), "cell.h"),
    (lambda d: d["solver"].update(method="apgd", criterion="residual"), "solver.method"),
    (lambda d: d["stages"][0].update(solver={"method": "apgd", "criterion": "residual"}), "stages.0.solver.method"),
    (lambda d: d["stages"][0].update(solver={"overlap_correction": "position"}), "stages.0.solver.overlap_correction"),
])
def test_bad_wall_input_names_the_key(tmp_path, edit, key):
    d = {
        "simulation": {"dimension": 2, "dt": 2e-4, "seed": 3, "gravity": [0.0, -9.81]},
        "particles": {"count": 60, "density": 2600.0, "radius": {"distribution": "mono", "value": 1e-3}},
        "cell": {"h": [[0.012, 0.0], [0.0, 0.03]]},
        "walls": {},
        "solver": {},
        "stages": [{"until": {"steps": 10}, "control": {"xx": {"strain_rate": 0.0}}}],
    }
    edit(d)
    with pytest.raises(CaseError) as e:
        case_from_dict(d)
    assert any(p == key or p.startswith(key) for p, _ in e.value.problems), e.value.problems


def test_gap_under_two_diameters_is_refused(tmp_path):
    """exit 2 through the CLI, naming the key, no traceback."""
    import subprocess
    import sys

    import tomli_w

    d = {
        "simulation": {"dimension": 2, "dt": 2e-4, "seed": 3},
        "particles": {"count": 10, "density": 2600.0, "radius": {"distribution": "mono", "value": 1e-3}},
        "cell": {"h": [[0.05, 0.0], [0.0, 0.0039]]},
        "walls": {},
        "stages": [{"until": {"steps": 10}, "control": {"xx": {"strain_rate": 0.0}}}],
    }
    p = tmp_path / "case.toml"
    p.write_text(tomli_w.dumps(d))
    r = subprocess.run([sys.executable, "-m", "cdsim", "run", str(p), "-o", str(tmp_path / "out")],
                       capture_output=True, text=True)
    assert r.returncode == 2, r.stderr
    assert "cell.h" in r.stderr and "two largest diameters" in r.stderr
    assert "Traceback" not in r.stderr


@pytest.mark.parametrize("dim", [2, 3])
def test_rough_walls_carry_their_grains_and_the_stress(tmp_path, dim):
    """Rough walls (a layer of glued grains from the case's size distribution): a gas compressed by the top
    wall under sigma, then sheared by sliding it. The glued grains move exactly with their wall; no mobile
    grain crosses a wall; at the end of the compression (at rest) both walls carry sigma and the mean stress
    of the layer (mobile and glued grains, glue included: Stepper._glue_moment) equals it within 1 %."""
    sigma = 1.0e4
    if dim == 2:
        h = [[0.016, 0.0], [0.0, 0.03]]
        control = {"xx": {"strain_rate": 0.0}}
        count = 70
    else:
        h = [[0.009, 0.0, 0.0], [0.0, 0.009, 0.0], [0.0, 0.0, 0.016]]
        control = {c: {"strain_rate": 0.0} for c in ("xx", "yy", "xy")}
        count = 90
    stages = [{"name": "compress", "until": {"steps": 1500}, "control": control,
               "walls": {"top": {"normal": {"stress": sigma}}}},
              {"name": "slide", "until": {"steps": 300}, "control": control,
               "walls": {"top": {"normal": {"stress": sigma}, "x": {"velocity": 0.05}}}}]
    d = rough_layer(count, h, stages, 5, dim=dim, max_iterations=3000)
    case = case_from_dict(d)
    from cdsim.initial import initial_state

    st0 = initial_state(case)
    nm = st0.walls.n_mobile
    assert st0.n > nm and set(np.unique(st0.walls.glued_wall)) == {0, 1}
    res = run_case(case, tmp_path / "run")
    assert res.exit_code == 0, res.message
    log = pd.read_csv(tmp_path / "run" / "log.csv")
    rest = log[log.stage == "compress"].iloc[-1]
    for col in ("wall_top_normal_stress", "wall_bottom_normal_stress", f"stress_{'yz'[dim - 2] * 2}"):
        assert rest[col] == pytest.approx(sigma, rel=1e-2), col
    from cdsim.io.checkpoint import load_state

    st, _ = load_state(tmp_path / "run" / "checkpoint.h5")
    a = dim - 1
    x0 = st0.s @ st0.h.T
    x1 = st.s @ st.h.T + st.image @ st.h.T - st0.image @ st0.h.T
    for w in (0, 1):
        g = nm + np.nonzero(st.walls.glued_wall == w)[0]
        np.testing.assert_allclose(x1[g] - x0[g], np.broadcast_to(st.walls.disp[w], (g.size, dim)), atol=1e-12)
    y = (st.s[:nm, a] * st.h[a, a])
    assert np.all(y > st.walls.pos[0]) and np.all(y < st.walls.pos[1])
    assert st.walls.disp[1, 0] == pytest.approx(0.05 * 300 * 2e-4, rel=1e-12)


@pytest.mark.parametrize("dim", [2, 3])
def test_slab_volumes_are_exact(dim):
    """The profiles' analytic cut of a grain by slab planes: the pieces add up to the grain's volume, and a
    slab through the centre holds the exact segment (2D: r^2 (2 asin(t) + sin(2 asin t)) / 2 ... checked
    against a fine numerical quadrature)."""
    from cdsim.post.profiles import segment_fraction, slab_volume

    rng = np.random.default_rng(0)
    z = rng.uniform(0.0, 10.0, 40)
    r = rng.uniform(0.5, 1.5, 40)
    edges = np.linspace(-2.0, 12.0, 57)
    v = slab_volume(z, r, edges, dim)
    full = np.pi * r ** 2 if dim == 2 else 4.0 / 3.0 * np.pi * r ** 3
    np.testing.assert_allclose(v.sum(axis=1), full, rtol=1e-12)
    # one slab [z - r/3, z + r/2] against quadrature of the cross-section
    t = np.linspace(-r[0] / 3.0, r[0] / 2.0, 200001)
    cross = 2.0 * np.sqrt(r[0] ** 2 - t ** 2) if dim == 2 else np.pi * (r[0] ** 2 - t ** 2)
    exact = np.trapezoid(cross, t)
    got = slab_volume(z[:1], r[:1], np.array([z[0] - r[0] / 3.0, z[0] + r[0] / 2.0]), dim)[0, 0]
    assert got == pytest.approx(exact, rel=1e-8)
    frac = segment_fraction(rng.uniform(0, 10, 30), rng.uniform(0, 10, 30), np.linspace(-1.0, 11.0, 25))
    np.testing.assert_allclose(frac.sum(axis=1), 1.0, rtol=1e-12)


def test_snapshots_and_profiles_of_a_plane_shear(tmp_path):
    """A short plane shear between rough walls: the frames hold the walls (planes at the walls' positions,
    glued flags) and the flat-wall contacts; the profiles across the gap add up: the packing fraction
    integrated over the gap is the grains' volume over the period, the velocity grows from the bottom wall's
    (0) to the top wall's, and the mean normal stress of the slabs equals the layer's sigma_yy."""
    from cdsim.post.profiles import gap_profiles
    from cdsim.post.runfolder import RunFolder

    ctl = {"xx": {"strain_rate": 0.0}}
    stages = [{"name": "compress", "until": {"steps": 800}, "control": ctl,
               "walls": {"top": {"normal": {"stress": 1.0e4}}}},
              {"name": "shear", "until": {"steps": 400}, "control": ctl,
               "walls": {"top": {"normal": {"stress": 1.0e4}, "x": {"velocity": 0.3}}}}]
    d = rough_layer(120, [[0.02, 0.0], [0.0, 0.04]], stages, 2, tolerance=0.03, output={"snapshot_every": 50})
    res = run_case(case_from_dict(d), tmp_path / "run")
    assert res.exit_code == 0, res.message
    rf = RunFolder(tmp_path / "run")
    fr = rf.frame(-1)
    log = pd.read_csv(tmp_path / "run" / "log.csv")
    last = log.iloc[-1]
    np.testing.assert_allclose(fr["wall_position"], [last.wall_bottom_position, last.wall_top_position], rtol=1e-12)
    assert np.count_nonzero(fr["wall"] >= 0) > 10 and np.all(fr["wall"][:120] == -1)
    from cdsim.post.profiles import frame_profiles

    # every grain lies between the planes: the integral of phi over the gap is the grains' area per period
    gap = float(fr["wall_position"][1] - fr["wall_position"][0])
    edges = np.linspace(0.0, gap, 41)
    one = frame_profiles(fr, edges, 2600.0)
    total = float(np.sum(np.pi * fr["radius"] ** 2))
    assert float(np.sum(one["phi"]) * (gap / 40) * 0.02) == pytest.approx(total, rel=1e-12)
    prof = gap_profiles(rf, window=(0.0, 1e9), bins_per_d=2)
    v = prof["velocity_x"]
    ok = np.isfinite(v)
    assert v[ok][0] < 0.1 * 0.3 and v[ok][-1] > 0.5 * 0.3
    assert np.all(np.isfinite(prof["sigma_zz"]))


def test_walls_are_never_crossed_in_a_long_shear(tmp_path):
    """Plane shear between rough walls to a wall strain gamma_w > 10 above the shear rate of the fastest shipped
    case (plane_shear_3d, 8.7 /s; plane_shear 8.2 /s): no grain centre ever beyond a wall (the run would stop:
    wall_crossings), and no overlap beyond the allowance. The allowance is a bound of every converged solve (it
    sweeps on until no end-of-step overlap passes it; the pull-back aims at half of it): over the shear no step
    passes it (measured: 0.79 x at most), and in the compression, where the gas hits the walls, only a step that
    stopped at max_iterations may (measured: 1.25 x in one such step; before the bound, at the same allowance as
    where the pull-back started: 1.17 x in the shear, 2.6 x in the compression, docs/walls.md)."""
    from cdsim.io.checkpoint import load_state

    allowance = 3e-3
    ctl = {"xx": {"strain_rate": 0.0}}
    stages = [{"name": "compress", "until": {"steps": 600}, "control": ctl,
               "walls": {"top": {"normal": {"stress": 1.0e4}}}},
              {"name": "shear", "until": {"time": 1.3}, "control": ctl,
               "walls": {"top": {"normal": {"stress": 1.0e4}, "x": {"velocity": 0.25}}}}]
    d = rough_layer(90, [[0.016, 0.0], [0.0, 0.04]], stages, 4, output={"log_every": 1})
    case = case_from_dict(d)
    res = run_case(case, tmp_path / "run")
    assert res.exit_code == 0, res.message
    log = pd.read_csv(tmp_path / "run" / "log.csv")
    sh = log[log.stage == "shear"]
    gamma = (sh.wall_top_displacement_x.iloc[-1] - sh.wall_top_displacement_x.iloc[0]) / sh.wall_gap.mean()
    assert gamma > 10.0
    assert gamma / 1.3 > 8.7   # the shear rate of the fastest shipped case, plane_shear_3d (0.26 m/s over 30 mm)
    st, _ = load_state(tmp_path / "run" / "checkpoint.h5")
    bound = allowance * 2.0 * float(st.radius.mean())   # the allowance is a fraction of the mean diameter
    assert sh.max_overlap.max() <= bound
    # a solve that stops before max_iterations has met the bound
    assert log[log.iterations < case.solver.max_iterations].max_overlap.max() <= bound


def test_energy_balance_with_moving_walls(tmp_path):
    """A layer under gravity between rough walls, the top one stress-controlled, then sliding: over each stage
    the change of the grains' kinetic energy equals the walls' contact work plus gravity's work plus the
    pull-back's, less friction and inelastic dissipation, within 2e-3 of the turnover."""
    ctl = {"xx": {"strain_rate": 0.0}}
    stages = [{"name": "compress", "until": {"steps": 500}, "control": ctl,
               "walls": {"top": {"normal": {"stress": 5.0e3}}}},
              {"name": "shear", "until": {"steps": 500}, "control": ctl,
               "walls": {"top": {"normal": {"stress": 5.0e3}, "x": {"velocity": 0.2}}}}]
    d = rough_layer(100, [[0.02, 0.0], [0.0, 0.035]], stages, 6, gravity=[0.0, -9.81],
                    contact={"restitution_normal": 0.3})
    res = run_case(case_from_dict(d), tmp_path / "run")
    assert res.exit_code == 0, res.message
    log = pd.read_csv(tmp_path / "run" / "log.csv")
    ke0 = 0.0
    for _, g in log.groupby("stage_index", sort=True):
        end = g.iloc[-1]
        work = end.work_walls + end.work_gravity + end.work_correction + end.work_stress + end.work_strain
        diss = end.dissipation_friction + end.dissipation_inelastic + end.dissipation_cell
        dke = end.kinetic_energy - ke0
        assert abs(end.work_walls) > 0
        assert abs(work - diss - dke) <= 2e-3 * (abs(work) + diss), (work, diss, dke)
        ke0 = end.kinetic_energy


def test_interrupted_wall_run_resumes_bitwise(tmp_path):
    """A rough-wall layer under gravity with a stress-controlled, sliding top wall, interrupted (SIGINT) between
    checkpoints and resumed with `cdsim resume`: the log, every snapshot (walls included) and the final
    checkpoint equal the uninterrupted run's bit for bit."""
    from test_faults import assert_interrupted_run_resumes_bitwise

    ctl = {"xx": {"strain_rate": 0.0}}
    stages = [{"name": "compress", "until": {"steps": 300}, "control": ctl,
               "walls": {"top": {"normal": {"stress": 5.0e3}}}},
              {"name": "shear", "until": {"steps": 300}, "control": ctl,
               "walls": {"top": {"normal": {"stress": 5.0e3}, "x": {"velocity": 0.2}}}}]
    d = rough_layer(80, [[0.02, 0.0], [0.0, 0.03]], stages, 8, gravity=[0.0, -9.81],
                    output={"snapshot_every": 100, "checkpoint_every": 150})
    assert_interrupted_run_resumes_bitwise(d, tmp_path, 407)


def test_wall_accuracy_cases_at_a_small_size(tmp_path):
    """The wall cases of cdsim bench accuracy (cdsim/bench_walls.py), which its CI size leaves out: the column
    (50 disks) passes its exact check, the bottom wall carrying the weight; the wall-effect profile (its quick
    size) has its first peak within one diameter of the wall and a core packing fraction of a dense packing."""
    from cdsim import bench_walls

    size = dict(bench_walls.WALL_SIZES["quick"], n_column=50)
    checks, info = bench_walls.case_column(tmp_path, size)
    assert checks[0].passed, checks[0]
    assert info["wall_stress"] == pytest.approx(info["weight"], rel=1e-3)
    checks, info = bench_walls.case_wall_effect(tmp_path, size)
    assert 0.0 < info["first_peak_d"] < 1.0
    assert 0.5 < info["core_phi"] < 0.9


def test_a_wall_leaving_the_box_stops_the_run(tmp_path):
    """A wall driven outwards without end reaches the edge of the box that holds the layer (cdsim/walls.py,
    BOX_ROOM): the divergence guard stops the run there (exit 1) and says so, before a grain could meet the
    periodic image of the other wall."""
    stages = [{"until": {"steps": 400}, "control": {"xx": {"strain_rate": 0.0}},
               "walls": {"top": {"normal": {"velocity": 1.0}}}}]
    res = run_case(_layer_case(tmp_path, stages), tmp_path / "run")
    assert res.exit_code == 1
    assert "left the box" in res.message


def test_imposed_wall_shear_stress_below_yield_is_carried(tmp_path):
    """The top wall under a normal stress sigma and a shear stress tau = 0.15 sigma (below the layer's yield
    stress ratio, ~0.3 for mu = 0.5): the layer creeps, then stops; at equilibrium (the rule checks every
    stress-controlled wall degree of freedom) the top wall applies tau, the bottom wall -tau, within 1 % of sigma."""
    sigma, tau = 1.0e4, 1.5e3
    ctl = {"xx": {"strain_rate": 0.0}}
    stages = [{"name": "compress", "until": {"equilibrium": True, "max_steps": 6000}, "control": ctl,
               "walls": {"top": {"normal": {"stress": sigma}}}},
              {"name": "load", "until": {"equilibrium": True, "max_steps": 6000}, "control": ctl,
               "walls": {"top": {"normal": {"stress": sigma}, "x": {"stress": tau}}}}]
    d = rough_layer(100, [[0.02, 0.0], [0.0, 0.035]], stages, 9)
    res = run_case(case_from_dict(d), tmp_path / "run")
    assert res.exit_code == 0, res.message
    last = pd.read_csv(tmp_path / "run" / "log.csv").iloc[-1]
    assert last.wall_top_shear_x == pytest.approx(tau, abs=0.01 * sigma)
    assert last.wall_bottom_shear_x == pytest.approx(-tau, abs=0.01 * sigma)
    assert last.wall_top_normal_stress == pytest.approx(sigma, rel=1e-2)
    assert abs(last.wall_top_displacement_x) > 0.0   # it crept before it stopped


def test_plane_shear_bench_ramps_the_wall_to_speed():
    """cdsim/bench_walls.py: the walls_mu_of_I plane shears bring the top wall to its speed in increments of at
    most WALL_RAMP_DV (a rigid rough wall set in motion at 14 m/s at once threw the stress-controlled wall up
    and the layer became a gas); each ramp stage travels half the gap; slow shears start at once, and every
    stage keeps the wall's normal stress."""
    from cdsim.bench_walls import P0, WALL_RAMP_DV, plane_shear_stages

    gap = 0.17
    slow = plane_shear_stages(1.39, 7.3, gap)
    assert [s["name"] for s in slow] == ["compress", "shear"]
    fast = plane_shear_stages(13.9, 0.15, gap)
    speeds = [0.0] + [s["walls"]["top"]["x"]["velocity"] for s in fast[1:]]
    assert speeds[-1] == 13.9 and len(fast) == 2 + 6
    assert max(np.diff(speeds)) <= WALL_RAMP_DV + 1e-12 and min(np.diff(speeds)) > 0.0
    for s, v in zip(fast[1:-1], speeds[1:-1], strict=True):
        assert s["until"]["time"] * v == pytest.approx(0.5 * gap)
    assert all(s["walls"]["top"]["normal"] == {"stress": P0} for s in fast)
    case_from_dict(rough_layer(60, [[0.016, 0.0], [0.0, 0.04]], fast, 1))   # a valid case
