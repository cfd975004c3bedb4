"""Partial periodicity (seed §5): two flat walls bound the last axis a = d - 1 (y in 2D, z in 3D), the other
axes stay periodic with their h controls.

Why the last axis: h is upper triangular, so the real coordinate along the last axis is h_aa s_a alone; with
the bounded axis's row and column of h held at 0 off the diagonal (config.WALL_REPLACED: yy, xy in 2D; zz,
xz, yz in 3D) the walls are planes of constant s_a. h_aa is a fixed box height that contains the layer with
room on both sides (BOX_ROOM), so that no periodic image across the bounded axis comes within reach of the
detection; the walls move inside it.

The walls are two bodies of the contact solve (body N + w, w = 0 bottom, 1 top: cdsim/core/walls.py), with one
degree of freedom per axis: the normal one (along a) and the tangential ones, each with an imposed velocity
(inverse mass 0 in the sweep) or an imposed stress (the wall's mass M and the external force sigma A, A the
wall area, solved implicitly in the same Gauss-Seidel sweep: the wall is one more body, as the cell is).
Velocities are, like the grains', relative to the affine field of the periodic directions: a wall stretches
with h_xx (h_yy, h_xy in 3D) as the grains do.

Sign conventions (docs/case-reference.md, [walls]): a normal stress is compressive (it pushes the wall into
the layer); a tangential stress is the force per unit area that the wall applies to the layer along +axis;
velocities are world components along +axis.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cdsim.config import AXIS, WALL_NAMES, WALL_TANGENTS, Case, Stage, WallMotion, WallStress, WallVelocity

#: room between each wall and the box boundary along the bounded axis, as a fraction of the gap (and at least
#: BOX_ROOM_DIAMETERS largest diameters): walls under stress control move inside it
BOX_ROOM = 0.5
BOX_ROOM_DIAMETERS = 4.0


@dataclass
class WallState:
    """pos (2,) positions of the bottom and top planes along the bounded axis [m]; vel (2, d) their velocities
    [m/s]; disp (2, d) displacement since the start of the run [m]; P (N, 2, d) the warm-start impulse of each
    grain-wall pair in the wall frame; mass [kg] (2D: per unit thickness)."""

    pos: np.ndarray
    vel: np.ndarray
    disp: np.ndarray
    P: np.ndarray
    mass: float
    # rough walls: the grains glued to the walls are the last ones of the state's arrays, from n_mobile on;
    # glued_wall (N - n_mobile,) int64 the wall (0, 1) each belongs to. Flat walls: n_mobile = N, glued_wall empty
    n_mobile: int = -1
    glued_wall: np.ndarray = None

    def __post_init__(self):
        if self.glued_wall is None:
            self.glued_wall = np.zeros(0, np.int64)
        if self.n_mobile < 0:
            self.n_mobile = int(self.P.shape[0])

    @property
    def gap(self) -> float:
        return float(self.pos[1] - self.pos[0])


def wall_area(h: np.ndarray) -> float:
    """Area of a wall per cell period: h_xx in 2D (per unit thickness), |h_xx h_yy| in 3D (walls normal to z)."""
    d = h.shape[0]
    return float(abs(np.prod(np.diag(h)[: d - 1])))


def layer_volume(h: np.ndarray, ws: WallState) -> float:
    return wall_area(h) * ws.gap


@dataclass
class WallControl:
    """One stage's control of the walls: stress (2, d) bool, the stress-controlled degrees of freedom (row w:
    wall w; column: axis); value (2, d) the imposed velocity [m/s] or stress [Pa] of each."""

    stress: np.ndarray
    value: np.ndarray

    @classmethod
    def from_stage(cls, stage: Stage, dim: int) -> WallControl:
        stress = np.zeros((2, dim), bool)
        value = np.zeros((2, dim))
        walls = stage.walls
        for w, name in enumerate(WALL_NAMES):
            motion = getattr(walls, name) if walls is not None else WallMotion()
            for key in ("normal",) + WALL_TANGENTS[dim]:
                a = dim - 1 if key == "normal" else AXIS[key]
                dof = getattr(motion, key) or WallVelocity(velocity=0.0)
                if isinstance(dof, WallStress):
                    stress[w, a] = True
                    value[w, a] = dof.stress
                else:
                    value[w, a] = dof.velocity
        return cls(stress, value)

    @property
    def imposes_motion(self) -> bool:
        """A degree of freedom held at a nonzero imposed velocity (the stage moves a wall whatever the grains do)."""
        return bool(np.any(~self.stress & (self.value != 0.0)))

    def inv_mass(self, mass: float) -> np.ndarray:
        """(2, d): 1/M on the stress-controlled degrees of freedom, 0 on the imposed ones."""
        return np.where(self.stress, 1.0 / mass, 0.0)

    def external_force(self, area: float) -> np.ndarray:
        """(2, d) the external force on each wall [N] (2D: per unit thickness) on its stress-controlled degrees
        of freedom: normal sigma A into the layer (+ on the bottom wall, - on the top), tangential tau A."""
        d = self.stress.shape[1]
        f = np.where(self.stress, self.value * area, 0.0)
        f[1, d - 1] = -f[1, d - 1]
        return f

    def free_velocity(self, vel: np.ndarray, mass: float, area: float, dt: float) -> np.ndarray:
        """The walls' velocities at the end of the step before any contact impulse: imposed values, and on the
        stress-controlled degrees of freedom v + dt F / M (the contact part comes from the sweep: implicit)."""
        return np.where(self.stress, vel + dt * self.external_force(area) / mass, self.value)


def auto_wall_mass(mass: np.ndarray) -> float:
    """'auto': the grains' total mass (a wall as heavy as the layer: its response time under a stress mismatch
    is the layer's own)."""
    return float(mass.sum())


def box_room(gap: float, rmax: float) -> float:
    return max(BOX_ROOM * gap, BOX_ROOM_DIAMETERS * 2.0 * rmax)


def layer_problems(case: Case, radius: np.ndarray, gap: float) -> list[tuple[str, str]]:
    """The gap rule: at least two largest diameters between the walls (rough walls: between their glued layers,
    each at most one largest diameter thick)."""
    dmax = 2.0 * float(radius.max())
    where = "cell.h" if case.cell.h is not None else "cell.packing_fraction"
    rough = case.walls.kind == "rough"
    need = (4.0 if rough else 2.0) * dmax
    if gap < need:
        what = " plus the two glued layers" if rough else ""
        return [(where, f"the gap between the walls (the cell's last axis, {gap:.4g} m) must be at least two "
                        f"largest diameters{what} ({need:.4g} m)")]
    return []


#: rough walls: the projected coverage of the glued layer of spheres on each plane (3D; a random gas of the
#: projected disks; a mobile sphere that reaches the plane through a hole meets it as a flat frictional wall);
#: 2D: a chain of touching disks
GLUED_COVERAGE_3D = 0.55


def glued_layer(radius_model, h_layer: np.ndarray, seed: int, wall: int):
    """(radii, in-plane reduced positions (M, d - 1)) of the grains glued to one wall, radii from the case's
    distribution. 2D: disks along x touching their neighbours (centres 2 sqrt(r_k r_k+1) apart, the chain
    stretched to the period, so neighbours touch or nearly); 3D: a random gas of projected disks at
    GLUED_COVERAGE_3D in the periodic xy cell (the project's generator), so that no two glued spheres overlap."""
    from cdsim.generate import generate_sample, sample_radii

    d = h_layer.shape[0]
    rng = np.random.default_rng([seed, 2, wall])
    if d == 2:
        L = float(h_layer[0, 0])
        rmean = float(np.mean(sample_radii(radius_model, 64, np.random.default_rng([seed, 3]))))
        r = sample_radii(radius_model, int(L / (2.0 * rmean) * 1.5) + 8, rng)
        step = 2.0 * np.sqrt(r * np.roll(r, -1))
        fits = np.nonzero(np.cumsum(step) <= L)[0]
        m = int(fits[-1]) + 1
        r = r[:m]
        step = 2.0 * np.sqrt(r * np.roll(r, -1))   # the last one closes the chain across the period
        x = np.concatenate([[0.0], np.cumsum(step)[:-1]]) * (L / step.sum())
        return r, (x / L)[:, None]
    h2 = h_layer[:2, :2]
    area = float(abs(np.linalg.det(h2)))
    r2 = float(np.mean(sample_radii(radius_model, 256, np.random.default_rng([seed, 3])) ** 2))
    m = max(2, int(GLUED_COVERAGE_3D * area / (np.pi * r2)))
    r, _, s2 = generate_sample(radius_model, m, 2, int(rng.integers(2 ** 31)), h=h2)
    return r, s2


def place_in_layer(s_gen: np.ndarray, radius: np.ndarray, h_layer: np.ndarray, h_gen_aa: float, offset: float,
                   glued=None) -> tuple[np.ndarray, np.ndarray, np.ndarray, WallState]:
    """(radius, s, h, walls) of a gas generated in a periodic cell whose last axis is h_gen_aa (the gap less
    2 offset, so that no grain touches a wall or a glued grain): the box h (last axis gap + 2 room), the reduced
    positions in it (the gas offset above the bottom wall), the walls at room and room + gap. glued: None (flat
    walls) or, per wall, (radii, in-plane reduced positions) of glued_layer: appended after the gas, each
    touching its plane."""
    d = h_layer.shape[0]
    a = d - 1
    gap = float(h_layer[a, a])
    rmax = float(radius.max())
    room = box_room(gap, rmax)
    h = h_layer.copy()
    h[a, a] = gap + 2.0 * room
    pos = np.array([room, room + gap])
    s = s_gen.copy()
    s[:, a] = (room + offset + s_gen[:, a] * h_gen_aa) / h[a, a]
    n = radius.shape[0]
    radii = [radius]
    rows = [s]
    owner = []
    if glued is not None:
        for w, (rg, sg) in enumerate(glued):
            sw = np.zeros((rg.shape[0], d))
            sw[:, :a] = sg
            sw[:, a] = (pos[0] + rg if w == 0 else pos[1] - rg) / h[a, a]
            radii.append(rg)
            rows.append(sw)
            owner.append(np.full(rg.shape[0], w, np.int64))
    radius_all = np.concatenate(radii)
    ws = WallState(pos=pos, vel=np.zeros((2, d)), disp=np.zeros((2, d)), P=np.zeros((n, 2, d)), mass=0.0,
                   n_mobile=n, glued_wall=np.concatenate(owner) if owner else np.zeros(0, np.int64))
    return radius_all, np.concatenate(rows), h, ws
