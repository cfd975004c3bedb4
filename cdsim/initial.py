"""The initial state of a run: a generated gas, or a saved state (``particles.from``).

Also the feasibility checks that need the sample itself (``cdsim validate`` runs them): the cell must be
at least two largest diameters plus the search margin wide in every direction, and a ``from`` file must
be a readable cdsim state of the same dimension, or a packing file (extended XYZ, LAMMPS data:
cdsim/io/packing_formats.py) without errors and without grains overlapping deeper than the run accepts.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from cdsim.config import Case, CaseError
from cdsim.control import auto_cell_mass
from cdsim.detect import min_width_required
from cdsim.generate import (
    GenerationError,
    cell_for_packing_fraction,
    generate_sample,
    perpendicular_widths,
    sample_radii,
)
from cdsim.io.checkpoint import NotAStateError, load_state
from cdsim.io.packing_formats import PackingFormatError, deep_overlaps, packing_format, read_packing
from cdsim.state import Energy, PairList, SimState, angular_array, grain_mass_inertia
from cdsim.step import AUTO_MARGIN
from cdsim.walls import auto_wall_mass, box_room, glued_layer, layer_problems, place_in_layer

#: most grains a generated sample may have (memory: about 1 kB per grain over all arrays)
MAX_COUNT = 10 ** 8


def resolve_from_path(case: Case, base_dir: Path | None) -> Path:
    p = Path(case.particles.from_)
    try:
        if not p.is_absolute() and base_dir is not None and not p.exists():
            alt = base_dir / p
            if alt.exists():
                return alt
    except (OSError, ValueError):  # an unusable path (embedded NUL, too long): load_state says so
        pass
    return p


def from_format(case: Case, path: Path) -> str:
    """The format of the particles.from file: particles.format, else by the file's name."""
    return case.particles.format or packing_format(path)


def imported_state(case: Case, path: Path, fmt: str) -> SimState:
    """The state of a packing file (extended XYZ, LAMMPS data): positions, radii, cell, velocities and spins
    from the file, masses from its densities (LAMMPS) or from particles.density, ids from the file. Raises
    CaseError naming particles.from (with the file's line and column) or particles.density."""
    try:
        pk = read_packing(path, fmt, case.dim)
    except PackingFormatError as e:
        raise CaseError([("particles.from", str(e))]) from None
    density = pk.density if case.particles.density is None else case.particles.density
    if density is None:
        what = "an extended XYZ file" if fmt == "extxyz" else f"a {fmt} file"
        raise CaseError([("particles.density", f"required with particles.from = {str(path)!r}: {what} holds no "
                                               "density (give the grain density in kg/m^3)")])
    st = state_from_arrays(pk.position, pk.radius, pk.h, density=density, velocities=pk.velocity,
                           angular_velocities=pk.angular_velocity)
    st.ids = pk.ids.copy()
    bad = state_problems(st, path)
    if bad:
        raise CaseError([("particles.from", b) for b in bad])
    from cdsim.run import GUARD_OVERLAP

    rmin = float(st.radius.min())
    count, worst = deep_overlaps(st.s, st.radius, st.h, GUARD_OVERLAP * rmin)
    if worst is not None:
        i, j, ov = worst
        li, lj = int(pk.line[i]), int(pk.line[j])
        more = f"; {count} pairs overlap that deeply" if count > 1 else ""
        who = (f"atom-IDs {int(st.ids[i]) + 1}, {int(st.ids[j]) + 1}" if fmt == "lammps-data"
               else f"ids {int(st.ids[i])}, {int(st.ids[j])}")
        raise CaseError([("particles.from", str(PackingFormatError(
            path, lj, 1, f"the grains of lines {li} and {lj} ({who}) overlap by {ov:.4g}, deeper than a run accepts "
                         f"({GUARD_OVERLAP:g} x the smallest radius = {GUARD_OVERLAP * rmin:.4g}: the divergence "
                         f"guard would stop it){more}")))])
    return st


def state_problems(st: SimState, path) -> list[str]:
    """What makes a loaded state unusable as a starting point (NaN, non-positive masses, a bad cell)."""
    probs = []
    for name in ("s", "v", "w", "radius", "mass", "inertia", "h", "hdot"):
        a = getattr(st, name)
        if not np.all(np.isfinite(a)):
            probs.append(f"{name} has NaN or Inf values")
    if st.n < 2:
        probs.append(f"it holds {st.n} grain(s), at least 2 are needed")
    for name in ("radius", "mass", "inertia"):
        a = getattr(st, name)
        if a.size and not np.all(a > 0):
            probs.append(f"{name} must be > 0 for every grain")
    h = st.h
    if h.shape != (st.dim, st.dim) or np.any(np.tril(h, -1) != 0) or not np.all(np.diag(h) > 0):
        probs.append("the cell h is not upper triangular with a positive diagonal")
    if st.s.size and (np.any(st.s < 0) or np.any(st.s > 1)):
        probs.append("reduced coordinates s lie outside [0, 1]")
    return [f"{path}: not a usable cdsim state: {p}" for p in probs]


def _width_text(w: float, need: float) -> tuple[str, str]:
    """The two widths with enough digits to tell them apart."""
    for digits in (4, 6, 8, 10, 12, 17):
        a, b = f"{w:.{digits}g}", f"{need:.{digits}g}"
        if a != b:
            return a, b
    return repr(w), repr(need)


def margin_for(case: Case, radius: np.ndarray) -> float:
    m = case.detection.margin
    return AUTO_MARGIN * float(radius.mean()) if m == "auto" else float(m)


def feasibility_problems(case: Case, base_dir: Path | None = None) -> list[tuple[str, str]]:
    """Checks that need the sample (radii and cell) rather than the schema alone."""
    problems = []
    dim = case.dim
    if case.particles.from_ is not None and from_format(case, resolve_from_path(case, base_dir)) != "cdsim":
        path = resolve_from_path(case, base_dir)
        try:
            st = imported_state(case, path, from_format(case, path))
        except CaseError as e:
            return e.problems
        radius, h = st.radius, st.h
        where = "particles.from"
    elif case.particles.from_ is not None:
        path = resolve_from_path(case, base_dir)
        try:
            st, _ = load_state(path)
        except NotAStateError as e:
            return [("particles.from", str(e))]
        if st.dim != dim:
            return [("particles.from", f"{path} holds a {st.dim}D state but simulation.dimension = {dim}")]
        bad = state_problems(st, path)
        if bad:
            return [("particles.from", b) for b in bad]
        radius, h = st.radius, st.h
        where = "particles.from"
    else:
        if case.particles.count > MAX_COUNT:
            return [("particles.count", f"{case.particles.count} grains: at most {MAX_COUNT:.0e} (memory)")]
        rng = np.random.default_rng(case.simulation.seed)
        try:
            radius = sample_radii(case.particles.radius, case.particles.count, rng)
        except GenerationError as e:
            return [("particles.radius", str(e))]
        if case.cell.h is not None:
            h = np.array(case.cell.h, float)
            where = "cell.h"
        else:
            h = cell_for_packing_fraction(radius, dim, case.cell.packing_fraction)
            where = "cell.packing_fraction"
        vol = float(np.sum(np.pi * radius ** 2 if dim == 2 else 4 / 3 * np.pi * radius ** 3))
        phi = vol / float(np.linalg.det(h))
        if case.walls is not None:
            # the layer: the gap rule, and the gas is generated one largest diameter thinner (_layer_sample);
            # the width rule below is for the periodic axes, in the box (cdsim/walls.py)
            gap = float(h[dim - 1, dim - 1])
            bad = layer_problems(case, radius, gap)
            if bad:
                return bad
            phi *= gap / (gap - 2.0 * float(radius.max()) * (3.0 if case.walls.kind == "rough" else 1.0))
            h = h.copy()
            h[dim - 1, dim - 1] = gap + 2.0 * box_room(gap, float(radius.max()))
        from cdsim.config import MAX_GENERATED_PACKING_FRACTION

        if phi > MAX_GENERATED_PACKING_FRACTION[dim]:
            problems.append((where, f"the grains fill {phi:.3f} of the cell: not reachable by the generator "
                                    f"(at most {MAX_GENERATED_PACKING_FRACTION[dim]} in {dim}D)"))
    margin = margin_for(case, radius)
    if case.detection.alert != "auto" and case.detection.alert >= margin:
        problems.append(("detection.alert", f"{case.detection.alert} must be smaller than the margin {margin:.4g}"))
    need = min_width_required(radius, margin)
    w = float(perpendicular_widths(h).min())
    if not w >= need:
        ws, needs = _width_text(w, need)
        problems.append((where, f"the cell is {ws} wide but must be at least {needs} (two largest "
                                f"diameters {4 * radius.max():.4g} + search margin {margin:.4g}): use more "
                                "grains or a larger cell"))
    elif case.walls is None:
        problems += _shear_width_problems(case, h, need, where)
    return problems


def _shear_width_problems(case: Case, h: np.ndarray, need: float, where: str) -> list[tuple[str, str]]:
    """A shear tilts the cell (up to h_kl / h_kk = 1/2 before each remap), which narrows it: a cell at the
    minimum width would fail at the first rebuild of its shear stage (exit 1). Checked for the first stage
    that shears, when every stage before it (and the stage itself) keeps the diagonal of h fixed, so that
    the cell's size is known. Any dimension: every sheared component kl reaches the tilt
    |h_kl/h_kk| + gamma_kl h_ll/h_kk (gamma_kl the stage's strain of kl), capped at 1/2 by the remap; the other
    tilts keep their value; the narrowest perpendicular width over the signs of the tilts is compared."""
    import itertools

    from cdsim.config import COMPONENTS, StrainRateControl, component_index

    d = case.dim
    diag = [c for c in COMPONENTS[d] if c[0] == c[1]]
    off = [c for c in COMPONENTS[d] if c[0] != c[1]]
    for k, stage in enumerate(case.stages):
        ctl = stage.control
        fixed = all(isinstance(ctl[c], StrainRateControl) and ctl[c].strain_rate == 0.0 for c in diag)
        if not fixed:
            return []
        sheared = [c for c in off if not (isinstance(ctl[c], StrainRateControl) and ctl[c].strain_rate == 0.0)]
        if not sheared:
            continue
        u = stage.until
        # the remap brings a tilt back into [-1/2, 1/2] at the end of the step that passes it, so the
        # detector (start of a step) never sees more than 1/2
        cap = 0.5
        tilts = {}
        for c in off:
            r, col = component_index(c)
            tau0 = abs(float(h[r, col] / h[r, r]))
            if c not in sheared:
                tilts[c] = tau0
                continue
            x = ctl[c]
            if not isinstance(x, StrainRateControl) or not case.cell.remap:
                gamma = math.inf
            elif u.strains().get(c) is not None:
                gamma = abs(u.strains()[c])
            elif u.time is not None:
                gamma = abs(x.strain_rate) * u.time
            elif u.steps is not None:
                gamma = abs(x.strain_rate) * (stage.dt or case.simulation.dt) * u.steps
            else:
                gamma = math.inf
            tau = min(tau0 + gamma * float(h[col, col] / h[r, r]), cap if case.cell.remap else math.inf)
            if not math.isfinite(tau):
                return []
            tilts[c] = tau
        w = math.inf
        for signs in itertools.product((1.0, -1.0), repeat=len(off)):
            hw = np.diag(np.diag(h)).astype(float)
            for sgn, c in zip(signs, off, strict=True):
                r, col = component_index(c)
                hw[r, col] = sgn * tilts[c] * hw[r, r]
            w = min(w, float(perpendicular_widths(hw).min()))
        if w < need:
            scale = need / w
            ws, needs = _width_text(w, need)
            tilt_text = ", ".join(f"h_{c}/h_{c[0]}{c[0]} = {tilts[c]:.3g}" for c in sheared)
            remapped = " (then remapped)" if any(tilts[c] == cap for c in sheared) else ""
            sizes = ", ".join(f"h_{c} = {float(h[component_index(c)]) * scale:.7g}" for c in diag)
            return [(where, f"stages.{k} shears the cell up to a tilt {tilt_text}{remapped}, which narrows it to "
                            f"{ws}, below the minimum width {needs}: make the cell at least {scale:.6g} times "
                            f"larger (e.g. {sizes})")]
        return []
    return []


def initial_state(case: Case, base_dir: Path | None = None) -> SimState:
    dim = case.dim
    if case.particles.from_ is not None:
        path = resolve_from_path(case, base_dir)
        fmt = from_format(case, path)
        if fmt != "cdsim":
            st = imported_state(case, path, fmt)
        else:
            try:
                st, _ = load_state(path)
            except NotAStateError as e:
                raise CaseError([("particles.from", str(e))]) from None
            bad = state_problems(st, path)
            if bad:
                raise CaseError([("particles.from", b) for b in bad])
            if case.particles.density is not None:
                st.mass, st.inertia = grain_mass_inertia(st.radius, case.particles.density, dim)
        # a new case starts its clocks, strains and budgets at this state; velocities, contacts and
        # their impulses (the warm start) are kept
        st.T_acc = np.eye(dim, dtype=np.int64)
        st.h0_run = st.h.copy()
        st.h0_stage = st.h.copy()
        st.step = 0
        st.time = 0.0
        st.stage = 0
        st.stage_step = 0
        st.stage_time = 0.0
        st.n_remaps = 0
        st.n_rebuilds = 0
        st.eq_hold = 0
        st.energy_run = Energy()
        st.energy_stage = Energy()
    else:
        # a sample that cannot be generated is bad input, named by its key (CaseError, exit 2)
        try:
            sample_radii(case.particles.radius, case.particles.count, np.random.default_rng(case.simulation.seed))
        except GenerationError as e:
            raise CaseError([("particles.radius", str(e))]) from None
        where = "cell.h" if case.cell.h is not None else "cell.packing_fraction"
        walls = None
        try:
            if case.walls is None:
                radius, h, s = generate_sample(case.particles.radius, case.particles.count, dim,
                                               case.simulation.seed, packing_fraction=case.cell.packing_fraction,
                                               h=None if case.cell.h is None else np.array(case.cell.h, float))
            else:
                radius, h, s, walls = _layer_sample(case)
        except GenerationError as e:
            raise CaseError([(where, str(e))]) from None
        n = radius.shape[0]
        mass, inertia = grain_mass_inertia(radius, case.particles.density, dim)
        if walls is not None:
            nm = walls.n_mobile
            walls.mass = auto_wall_mass(mass[:nm]) if case.walls.mass == "auto" else float(case.walls.mass)
        v = np.zeros((n, dim))
        if case.particles.velocity_rms > 0:
            # a separate stream, so that the sample does not depend on whether velocities are drawn
            rng = np.random.default_rng([case.simulation.seed, 1])
            v = rng.standard_normal((n, dim))
            v -= (mass[:, None] * v).sum(0) / mass.sum()
            v *= case.particles.velocity_rms / np.sqrt(np.mean(np.sum(v * v, axis=1)))
        w = np.zeros((n, 3))
        st = SimState(
            dim=dim, s=s, v=v, w=w, radius=radius, mass=mass, inertia=inertia, ids=np.arange(n, dtype=np.int64),
            image=np.zeros((n, dim), np.int64), disp=np.zeros((n, dim)), h=h.copy(), hdot=np.zeros((dim, dim)),
            T_acc=np.eye(dim, dtype=np.int64), h0_run=h.copy(), h0_stage=h.copy(), h_ref=h.copy(),
            pairs=PairList.empty(dim, 16), walls=walls,
        )
    st.cell_mass = (auto_cell_mass(st.mass, st.radius, st.h) * case.cell.mass_scale
                    if case.cell.mass == "auto" else float(case.cell.mass))
    return st


def _layer_sample(case: Case):
    """(radius, box h, s, walls) of a generated gas between two walls: the layer is the cell of cell.h or
    cell.packing_fraction (its last axis the gap), the gas generated in it less one largest diameter so that
    no grain touches a wall (cdsim/walls.py: place_in_layer). Raises CaseError on a gap under two largest
    diameters."""
    dim = case.dim
    radius = sample_radii(case.particles.radius, case.particles.count, np.random.default_rng(case.simulation.seed))
    h_layer = (np.array(case.cell.h, float) if case.cell.h is not None
               else cell_for_packing_fraction(radius, dim, case.cell.packing_fraction))
    gap = float(h_layer[dim - 1, dim - 1])
    bad = layer_problems(case, radius, gap)
    if bad:
        raise CaseError(bad)
    rmax = float(radius.max())
    rough = case.walls.kind == "rough"
    # the gas keeps clear of the planes (flat) or of the glued layers, at most one largest diameter thick
    offset = 3.0 * rmax if rough else rmax
    h_gen = h_layer.copy()
    h_gen[dim - 1, dim - 1] = gap - 2.0 * offset
    radius, h_gen, s_gen = generate_sample(case.particles.radius, case.particles.count, dim, case.simulation.seed,
                                           h=h_gen)
    glued = ([glued_layer(case.particles.radius, h_layer, case.simulation.seed, w) for w in (0, 1)] if rough
             else None)
    radius, s, h, walls = place_in_layer(s_gen, radius, h_layer, float(h_gen[dim - 1, dim - 1]), offset, glued)
    return radius, h, s, walls


def state_from_arrays(positions, radius, h, density: float = 1.0, velocities=None, angular_velocities=None,
                      mass=None, inertia=None) -> SimState:
    """A state from explicit real-space positions (N, d), radii and cell h (for tests, scripts, imports).

    Positions are wrapped into the cell; masses and moments of inertia follow from the density unless
    given (pass mass=np.inf for a grain that no impulse can move)."""
    h = np.array(h, float)
    dim = h.shape[0]
    radius = np.asarray(radius, float)
    n = radius.shape[0]
    pos = np.asarray(positions, float).reshape(n, dim)
    s = np.linalg.solve(h, pos.T).T
    image = np.floor(s).astype(np.int64)
    s = s - image
    m, I = grain_mass_inertia(radius, density, dim)
    if mass is not None:
        m = np.asarray(mass, float) * np.ones(n)
    if inertia is not None:
        I = np.asarray(inertia, float) * np.ones(n)
    v = np.zeros((n, dim)) if velocities is None else np.array(velocities, float).reshape(n, dim)
    w = np.zeros((n, 3)) if angular_velocities is None else angular_array(angular_velocities, n)
    return SimState(dim=dim, s=s, v=v, w=w, radius=radius, mass=m, inertia=I, ids=np.arange(n, dtype=np.int64),
                    image=image, disp=np.zeros((n, dim)), h=h.copy(), hdot=np.zeros((dim, dim)),
                    T_acc=np.eye(dim, dtype=np.int64), h0_run=h.copy(), h0_stage=h.copy(), h_ref=h.copy(),
                    pairs=PairList.empty(dim, 16))
