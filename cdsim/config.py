"""The case schema: pydantic v2 models of a TOML case (see docs/case-reference.md).

Validation happens once, here, at the edge: ``load_case(path, overrides)`` returns a frozen
:class:`Case` model, and that model (never a dict) travels inward. Every model forbids unknown keys,
so a typo is an error named by its TOML path, never a silent default.

Conventions (physics-notes.md): stresses are compression positive; the cell matrix h is upper
triangular, so the controllable components are xx, yy, xy (2D) and xx, yy, zz, xy, xz, yz (3D); the
strain rate of component kl is ``hdot_kl / h_ll``.

Error paths are dotted and 0-based for lists, exactly as ``--set`` overrides spell them:
``stages.1.control.xy.strain_rate`` is the xy strain rate of the second stage.
"""

from __future__ import annotations

import math
import os
import sys
from pathlib import Path
from types import UnionType
from typing import Annotated, Any, Literal, Union, get_args, get_origin

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    ValidationError,
    model_validator,
)

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

# --------------------------------------------------------------------------- constants

#: components of the upper-triangular cell matrix, per dimension, in the order used everywhere
COMPONENTS = {2: ("xx", "yy", "xy"), 3: ("xx", "yy", "zz", "xy", "xz", "yz")}
AXIS = {"x": 0, "y": 1, "z": 2}
#: largest packing fraction the generator reaches reliably in seconds (random gas + overlap removal);
#: beyond it the overlap removal slows down sharply as the random close packing (~0.84 in 2D, ~0.64 in 3D)
#: nears. Measured in 3D (uniform radii 0.8-1.2, 2 shared cores): 10^5 spheres at 0.4 in 1.5 s, at 0.55 in
#: 3-4 s (every distribution of the case format), at 0.6 in 15 s; 10^4 spheres at 0.62 take 45 s, 0.64 fails.
MAX_GENERATED_PACKING_FRACTION = {2: 0.80, 3: 0.55}


def component_index(name: str) -> tuple[int, int]:
    """'xy' -> (0, 1): row and column of a cell-matrix component."""
    return AXIS[name[0]], AXIS[name[1]]


class CaseError(Exception):
    """Bad input: carries every problem as (toml_path, message); the CLI prints them, exit 2."""

    def __init__(self, problems: list[tuple[str, str]]):
        self.problems = problems
        super().__init__("\n".join(f"{p}: {m}" if p else m for p, m in problems))


class _Model(BaseModel):
    # strict: TOML has real types, so "0.3" for a number or "yes" for a boolean is a user error
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True, strict=True)


PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0, allow_inf_nan=False)]
FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
UnitFloat = Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)]


# --------------------------------------------------------------------------- [simulation]
class Simulation(_Model):
    """[simulation]: dimension, seed and the default time step."""

    dimension: Literal[2, 3] = Field(2, description="2 (disks) or 3 (spheres)")
    seed: Annotated[int, Field(ge=0)] = Field(1, description="all randomness comes from here")
    dt: PositiveFloat = Field(description="time step [s] (a stage may override it)")
    gravity: list[FiniteFloat] | None = Field(
        None, description="body force per unit mass [m/s^2], one entry per axis; needs [walls] (off by default)"
    )


# --------------------------------------------------------------------------- [particles]
class Mono(_Model):
    distribution: Literal["mono"]
    value: PositiveFloat


class Uniform(_Model):
    distribution: Literal["uniform"]
    min: PositiveFloat
    max: PositiveFloat

    @model_validator(mode="after")
    def _order(self):
        if self.max < self.min:
            raise ValueError(f"max ({self.max}) must be >= min ({self.min})")
        return self


class Bidisperse(_Model):
    distribution: Literal["bidisperse"]
    small: PositiveFloat
    large: PositiveFloat
    large_fraction: UnitFloat = Field(0.5, description="number fraction of large grains")

    @model_validator(mode="after")
    def _order(self):
        if self.large < self.small:
            raise ValueError(f"large ({self.large}) must be >= small ({self.small})")
        return self


class Lognormal(_Model):
    distribution: Literal["lognormal"]
    median: PositiveFloat
    sigma: PositiveFloat = Field(description="standard deviation of ln(radius)")
    min: PositiveFloat | None = None
    max: PositiveFloat | None = None

    @model_validator(mode="after")
    def _bounds(self):
        lo = self.min if self.min is not None else 0.0
        hi = self.max if self.max is not None else math.inf
        if hi <= lo:
            raise ValueError(f"max ({hi}) must be > min ({lo})")
        if not (lo <= self.median <= hi):
            raise ValueError(f"median ({self.median}) must lie in [min, max] = [{lo}, {hi}]")
        return self


RadiusDistribution = Annotated[
    Mono | Uniform | Bidisperse | Lognormal, Field(discriminator="distribution")
]


class Particles(_Model):
    """[particles]: a generated sample (count, density, radius) or a saved state (from)."""

    count: Annotated[int, Field(ge=2)] | None = None
    density: PositiveFloat | None = Field(None, description="grain density [kg/m^3]")
    radius: RadiusDistribution | None = None
    velocity_rms: NonNegFloat = Field(
        0.0, description="rms speed of random initial fluctuating velocities [m/s] (generated samples)"
    )
    from_: str | None = Field(None, alias="from", description="file to start from: a cdsim checkpoint.h5, an "
                              "extended XYZ file (.xyz, .extxyz) or a LAMMPS data file (.data, .lmp, data.*)")
    format: Literal["cdsim", "extxyz", "lammps-data"] | None = Field(
        None, description="format of the from file; unset: by its name (cdsim/io/packing_formats.py)"
    )

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True, validate_default=True,
                              strict=True)

    @model_validator(mode="after")
    def _either_generated_or_loaded(self):
        if self.from_ is None and self.format is not None:
            raise ValueError("particles.format names the format of particles.from: give particles.from too")
        if self.from_ is None:
            missing = [k for k in ("count", "density", "radius") if getattr(self, k) is None]
            if missing:
                raise ValueError(
                    "a generated sample needs " + ", ".join(f"particles.{k}" for k in missing)
                    + " (or give particles.from = '<run>/checkpoint.h5')"
                )
        else:
            given = [k for k in ("count", "radius") if getattr(self, k) is not None]
            if given:
                raise ValueError(
                    "particles.from takes count and radii from the saved state: remove "
                    + ", ".join(f"particles.{k}" for k in given)
                )
            if self.velocity_rms:
                raise ValueError("particles.velocity_rms applies to generated samples only, not with from")
        return self


# --------------------------------------------------------------------------- [contact]
class Contact(_Model):
    """[contact]: Coulomb friction and the restitution coefficients of the formal velocities (eqs. 4-5)."""

    friction: NonNegFloat = Field(0.5, description="Coulomb coefficient mu")
    restitution_normal: UnitFloat = Field(0.0, description="e_n, in [0, 1]")
    restitution_tangential: UnitFloat = Field(0.0, description="e_t, in [0, 1]")


# --------------------------------------------------------------------------- [cell]
class Cell(_Model):
    """[cell]: the initial cell and the fictive mass of its degrees of freedom."""

    packing_fraction: Annotated[float, Field(gt=0, lt=1, allow_inf_nan=False)] | None = None
    h: list[list[FiniteFloat]] | None = Field(None, description="initial cell matrix, columns = basis vectors")
    mass: Literal["auto"] | PositiveFloat = Field("auto", description="m_h [kg], or 'auto'")
    mass_scale: PositiveFloat = Field(1.0, description="multiplies the 'auto' cell mass")
    max_strain_rate: Literal["auto"] | PositiveFloat = Field(
        "auto", description="bound on |hdot_kl/h_ll| of stress-controlled components [1/s]"
    )
    remap: bool = Field(True, description="Lees-Edwards modular remap when a tilt passes 1/2")

    @model_validator(mode="after")
    def _checks(self):
        if self.packing_fraction is not None and self.h is not None:
            raise ValueError("give either cell.packing_fraction or cell.h, not both")
        if self.mass != "auto" and self.mass_scale != 1.0:
            raise ValueError("cell.mass_scale multiplies the 'auto' mass only; with a number, scale it yourself")
        return self


# --------------------------------------------------------------------------- [detection]
class Detection(_Model):
    """[detection]: Verlet list skin and the solver's alert distance."""

    margin: Literal["auto"] | NonNegFloat = Field(
        "auto", description="Verlet skin [m]; auto = 0.5 x mean radius"
    )
    alert: Literal["auto"] | NonNegFloat = Field(
        "auto",
        description="gap [m] below which a candidate pair enters the solver; auto adapts to the speeds",
    )


# --------------------------------------------------------------------------- [solver]
#: solver.reduction: a fraction, or auto (cdsim/step.py, AUTO_REDUCTION: by the stage's drive)
Reduction = Literal["auto"] | Annotated[float, Field(ge=0, lt=1)]


class Solver(_Model):
    """[solver]: nonlinear Gauss-Seidel settings."""

    tolerance: PositiveFloat = Field(1.0e-3, description="epsilon_f of the stopping rule")
    max_iterations: Annotated[int, Field(ge=1)] = 1000
    min_iterations: Annotated[int, Field(ge=1)] = 2
    method: Literal["nlgs", "apgd", "newton"] = Field(
        "nlgs", description="nlgs: nonlinear Gauss-Seidel (seed §2.4); apgd: accelerated projected gradient with "
                            "restart; newton: semismooth Newton, sparse direct solves, frictionless scenes only "
                            "(docs/solver.md: both faster than nlgs on frictionless scenes only; serial)"
    )
    criterion: Literal["quad", "max", "error", "residual", "flow"] | None = Field(
        None,
        description="stopping rule (docs/solver.md); default quad for nlgs, residual for apgd and newton (apgd also "
                    "takes flow). quad: "
                    "rms impulse change of a sweep / mean normal impulse; max: largest change / mean normal impulse; "
                    "error: "
                    "estimated relative impulse error ||P - P*|| / ||P||; residual: rms scaled natural-map "
                    "residual / mean normal impulse (the log's residual column); flow: the residual velocity "
                    "it leaves / the flow's speed (fluctuations, deformation, or at rest the equilibrium "
                    "threshold's speed)",
    )
    relaxation: Annotated[float, Field(gt=0, lt=2)] = Field(1.0, description="over-relaxation factor")
    acceleration: Literal["none", "anderson"] = Field(
        "none", description="nlgs only: anderson = Anderson acceleration of the sweeps (an extrapolation from the "
                            "last 5 pairs of sweeps, projected on the cones, restarted when the change grows; "
                            "cdsim/core/anderson.py, docs/solver.md); not with criterion error"
    )
    threads: Annotated[int, Field(ge=1)] = Field(
        1, description="threads for detection and for the block-parallel sweep (Gauss-Seidel over strips of "
                       "grains; exact without a stress-controlled cell component, with one each strip sweeps with "
                       "its own copy of the cell, summed after the strips); 1 = serial"
    )
    overlap_tolerance: Literal["auto"] | NonNegFloat = Field(
        "auto", description="overlap allowance, fraction of the mean diameter: a converged solve leaves no "
                            "end-of-step overlap deeper (it sweeps on until none is); overlaps deeper than half "
                            "of it are pulled back to half of it; auto = 2 max(1e-4, tolerance) (2e-4 with "
                            "criterion flow); 0 = pulled back to contact, no bound"
    )
    reduction: Reduction = Field(
        "auto", description="nlgs only: a solve that meets its rule stops only once its residual velocity (the flow "
                            "rule's measure) is at most reduction x the warm start's, or within the flow rule's bound "
                            "at 1e-4; without it the error of a warm-started solve at rest grows from step to step "
                            "(docs/solver.md, \"The reduction condition\"); 0 = off; auto = 0.1 (0.03 for frictionless "
                            "grains) in a stage that imposes no motion (no strain-controlled component at a nonzero "
                            "rate, no wall at a nonzero imposed velocity: compressions, holds), 0 in a driven one "
                            "(a shear)"
    )
    non_growth: bool = Field(
        False, description="nlgs, with a reduction (auto or a number) in the stage: near rest (the grains' kinetic "
                           "energy within 10x the equilibrium threshold) a solve also stops no higher than the "
                           "residual velocity the previous step ended with, never asking for less than 0.03 (or the "
                           "reduction, if smaller) x the warm start's (docs/solver.md, \"The non-growth clause\")"
    )
    overlap_correction: Literal["velocity", "position"] = Field(
        "velocity", description="how an overlap deeper than half the allowance is removed: velocity = a separation "
                                "velocity in the contact law (it stays in the grains as kinetic energy); position = "
                                "split impulse, a position-level correction that changes no velocity "
                                "(cdsim/core/correction.py)"
    )

    @model_validator(mode="after")
    def _iters(self):
        if self.min_iterations > self.max_iterations:
            raise ValueError("min_iterations must be <= max_iterations")
        allowed = {"nlgs": None, "apgd": (None, "residual", "flow"), "newton": (None, "residual")}[self.method]
        if allowed is not None and self.criterion not in allowed:
            stops = " or ".join(repr(c) for c in allowed[1:])
            raise ValueError(f"criterion {self.criterion!r}: method {self.method!r} stops on {stops} only (its "
                             "iterates are not Gauss-Seidel sweeps: their change is no measure of convergence)")
        if self.method != "nlgs" and self.threads > 1:
            raise ValueError(f"threads > 1: method {self.method!r} is serial (use threads = 1, or method 'nlgs')")
        if self.acceleration == "anderson":
            if self.method != "nlgs":
                raise ValueError(f"acceleration 'anderson' accelerates Gauss-Seidel sweeps: method {self.method!r} "
                                 "has none (use method 'nlgs', or acceleration 'none')")
            if self.stopping_rule == "error":
                raise ValueError("acceleration 'anderson' with criterion 'error': the error estimate assumes the "
                                 "decay of plain Gauss-Seidel sweeps (use quad, max, residual or flow)")
        return self

    @property
    def stopping_rule(self) -> str:
        """The criterion in force: the one given, else quad (nlgs) or residual (apgd, newton)."""
        if self.criterion is not None:
            return self.criterion
        return "quad" if self.method == "nlgs" else "residual"


# --------------------------------------------------------------------------- [output]
class Output(_Model):
    """[output]: the run folder and the cadence of its files."""

    directory: str | None = Field(None, description="run folder; default runs/<case file stem>")
    snapshot_every: Annotated[int, Field(ge=0)] | None = Field(
        None, description="steps between snapshots (0: first and last only)"
    )
    snapshot_every_strain: PositiveFloat | None = None
    log_every: Annotated[int, Field(ge=1)] = 10
    checkpoint_every: Annotated[int, Field(ge=0)] = Field(
        1000, description="steps between checkpoints (0: at stage ends only)"
    )
    snapshot_contacts: bool = True

    @model_validator(mode="after")
    def _one_cadence(self):
        if self.snapshot_every is not None and self.snapshot_every_strain is not None:
            raise ValueError("give either snapshot_every or snapshot_every_strain, not both")
        return self


def one_of_two(first: tuple[str, type], second: tuple[str, type], both: str):
    """The type of a table that takes exactly one of two keys (``{ stress = ... }`` or ``{ strain_rate = ... }``
    of control.<kl>, ``{ velocity = ... }`` or ``{ stress = ... }`` of a wall's degree of freedom), with messages
    that name the real problem (both keys, none, an unknown key) instead of pydantic's union trace."""
    (ka, ca), (kb, cb) = first, second

    def kind(val):
        if isinstance(val, dict):
            keys = set(val)
            if {ka, kb} <= keys:
                raise ValueError(both)
            if not keys:
                raise ValueError(f"is empty: give {ka} = ... or {kb} = ...")
            bad = sorted(keys - {ka, kb})
            if bad:
                raise ValueError(f"unknown key(s) {', '.join(bad)}: use {ka} or {kb}")
        elif not isinstance(val, (ca, cb)):
            raise ValueError(f"must be a table: {{ {ka} = ... }} or {{ {kb} = ... }}")
        return val

    def tag(val):
        if isinstance(val, dict):
            return ka if ka in val else kb
        return ka if isinstance(val, ca) else kb

    return Annotated[Annotated[ca, Tag(ka)] | Annotated[cb, Tag(kb)], Discriminator(tag), BeforeValidator(kind)]


# --------------------------------------------------------------------------- [walls]
#: the axis that walls bound: the last one (y in 2D, z in 3D), the only axis whose real coordinate depends on its
#: reduced coordinate alone in an upper-triangular h (y = h_yy s_y in 2D, z = h_zz s_z in 3D)
WALL_NAMES = ("bottom", "top")
#: the cell components that the walls replace (the bounded axis's row and column), per dimension
WALL_REPLACED = {2: ("yy", "xy"), 3: ("zz", "xz", "yz")}
#: the wall's tangential degrees of freedom, per dimension
WALL_TANGENTS = {2: ("x",), 3: ("x", "y")}


class Walls(_Model):
    """[walls]: two walls (planes, bare or with glued grains) bound the last axis (y in 2D, z in 3D); the other
    axes stay periodic (seed §5).
    The layer between them is the cell's last axis: h_dd of cell.h, or of the cell that cell.packing_fraction
    sizes."""

    kind: Literal["flat", "rough"] = Field(
        "flat", description="flat: planes with their own friction; rough: each plane carries a layer of grains "
                            "glued to it, drawn from particles.radius (they move with the wall)")
    friction: NonNegFloat | None = Field(None, description="grain-wall Coulomb coefficient (default: "
                                                           "contact.friction)")
    mass: Literal["auto"] | PositiveFloat = Field(
        "auto", description="each wall's mass [kg] (2D: per unit thickness); 'auto' = the grains' total mass")


class WallVelocity(_Model):
    velocity: FiniteFloat = Field(description="imposed velocity of the wall along this axis [m/s]")


class WallStress(_Model):
    stress: FiniteFloat = Field(description="normal: compressive stress the wall applies to the layer [Pa]; "
                                            "tangential: shear stress it applies along +axis [Pa]")


WallDof = one_of_two(("velocity", WallVelocity), ("stress", WallStress),
                     "gives both velocity and stress: one degree of freedom takes exactly one")


class WallMotion(_Model):
    """stages.N.walls.bottom / .top: the control of each degree of freedom of one wall in this stage; a degree
    of freedom not given is held at velocity 0 (a wall does not move unless told)."""

    normal: WallDof = WallVelocity(velocity=0.0)
    x: WallDof = WallVelocity(velocity=0.0)
    y: WallDof | None = Field(None, description="3D only (held at velocity 0 when not given)")


class StageWalls(_Model):
    bottom: WallMotion = WallMotion()
    top: WallMotion = WallMotion()


# --------------------------------------------------------------------------- [[stages]]
class StressControl(_Model):
    stress: FiniteFloat = Field(description="target Cauchy stress sigma_kl [Pa], compression positive")


class StrainRateControl(_Model):
    strain_rate: FiniteFloat = Field(description="hdot_kl / h_ll [1/s]")


ControlValue = one_of_two(("stress", StressControl), ("strain_rate", StrainRateControl),
                          "gives both stress and strain_rate: exactly one is allowed")
class Until(_Model):
    """until: the stage ends when any given condition holds (limits and targets alike)."""

    time: PositiveFloat | None = None
    steps: Annotated[int, Field(ge=1)] | None = None
    strain_xx: FiniteFloat | None = None
    strain_yy: FiniteFloat | None = None
    strain_zz: FiniteFloat | None = None
    strain_xy: FiniteFloat | None = None
    strain_xz: FiniteFloat | None = None
    strain_yz: FiniteFloat | None = None
    equilibrium: bool = False
    max_time: PositiveFloat | None = Field(None, description="safety limit [s]")
    max_steps: Annotated[int, Field(ge=1)] | None = Field(None, description="safety limit [steps]")
    on_limit: Literal["stop", "continue"] = Field(
        "stop", description="what a reached safety limit does: stop the run (exit 3) or go on (exit 3 at the end)"
    )
    stress_tolerance: Annotated[float, Field(gt=0, lt=1)] = Field(
        0.005, description="equilibrium: |sigma_kl - target| <= this x p_ref on every stress-controlled kl"
    )
    kinetic_tolerance: PositiveFloat = Field(
        1.0e-6, description="equilibrium: translational kinetic energy per grain <= this x p_ref x <d>^dim"
    )
    hold_steps: Annotated[int, Field(ge=1)] = Field(50, description="equilibrium must hold this many steps")

    def strains(self) -> dict[str, float]:
        return {k[7:]: v for k, v in self.__dict__.items() if k.startswith("strain_") and v is not None}


class StageSolver(_Model):
    """stages.k.solver: the [solver] keys this stage sets for itself (each key not given is the case's [solver];
    threads is the case's only). A compression that must come to rest can take a tight flow rule and the shear
    after it the case's cheaper settings (docs/solver.md, "At rest")."""

    tolerance: PositiveFloat | None = None
    criterion: Literal["quad", "max", "error", "residual", "flow"] | None = None
    method: Literal["nlgs", "apgd", "newton"] | None = None
    max_iterations: Annotated[int, Field(ge=1)] | None = None
    min_iterations: Annotated[int, Field(ge=1)] | None = None
    relaxation: Annotated[float, Field(gt=0, lt=2)] | None = None
    acceleration: Literal["none", "anderson"] | None = None
    overlap_tolerance: Literal["auto"] | NonNegFloat | None = None
    overlap_correction: Literal["velocity", "position"] | None = None
    reduction: Reduction | None = None
    non_growth: bool | None = None

    @model_validator(mode="before")
    @classmethod
    def _no_threads(cls, data):
        if isinstance(data, dict) and "threads" in data:
            raise ValueError("threads is set once for the run, in [solver] (it sizes the neighbour detection and "
                             "the strips of the parallel sweep): remove it here")
        return data


class Stage(_Model):
    """One [[stages]] entry: controls per component, an end condition, optional overrides."""

    name: str | None = None
    dt: PositiveFloat | None = None
    until: Until
    control: dict[str, ControlValue]
    walls: StageWalls | None = None
    solver: StageSolver | None = None
    snapshot_every: Annotated[int, Field(ge=0)] | None = None
    snapshot_every_strain: PositiveFloat | None = None
    log_every: Annotated[int, Field(ge=1)] | None = None


# --------------------------------------------------------------------------- the case
class Case(_Model):
    """A whole case file."""

    simulation: Simulation
    particles: Particles
    contact: Contact = Contact()
    cell: Cell = Cell()
    detection: Detection = Detection()
    solver: Solver = Solver()
    output: Output = Output()
    walls: Walls | None = None
    stages: list[Stage] = Field(min_length=1)

    @model_validator(mode="after")
    def _cross_checks(self):
        problems: list[tuple[str, str]] = []
        dim = self.simulation.dimension
        comps = COMPONENTS[dim]
        if self.particles.from_ is None and self.cell.packing_fraction is None and self.cell.h is None:
            problems.append(("cell", "a generated sample needs cell.packing_fraction or cell.h"))
        if self.particles.from_ is not None and (
            self.cell.packing_fraction is not None or self.cell.h is not None
        ):
            problems.append(("cell", "particles.from takes the cell from the saved state: remove cell.h / "
                             "cell.packing_fraction"))
        if self.cell.h is not None:
            problems += _check_h(self.cell.h, dim)
        # the case's [solver] and each stage's merge with its own table (stages.k.solver)
        solvers = [("solver", self.solver)]
        for k, st in enumerate(self.stages):
            if st.solver is None:
                continue
            try:
                solvers.append((f"stages.{k}.solver", _merged_solver(self.solver, st.solver)))
            except ValidationError as e:
                problems += [(f"stages.{k}.solver" + (f".{key}" if key else ""), msg)
                             for key, msg in _pydantic_problems(e)]
        for where, sv in solvers:
            if sv.method == "newton" and self.contact.friction != 0.0:
                problems.append((f"{where}.method", f"'newton' solves frictionless scenes only (contact.friction = "
                                 f"{self.contact.friction}; with friction its line search stalls on dense packings: "
                                 "docs/solver.md); use 'nlgs'"))
        if self.cell.packing_fraction is not None:
            lim = MAX_GENERATED_PACKING_FRACTION[dim]
            if self.cell.packing_fraction > lim:
                problems.append(("cell.packing_fraction",
                                 f"{self.cell.packing_fraction} is not reachable by the generator "
                                 f"(random gas + overlap removal) in {dim}D: at most {lim}; "
                                 "compress the gas in a first stage instead"))
        names = set()
        for k, st in enumerate(self.stages):
            where = f"stages.{k}"
            if st.name is not None:
                if st.name in names:
                    problems.append((f"{where}.name", f"stage name '{st.name}' is used twice"))
                names.add(st.name)
            if st.snapshot_every is not None and st.snapshot_every_strain is not None:
                problems.append((where, "give either snapshot_every or snapshot_every_strain, not both"))
            replaced = WALL_REPLACED[dim] if self.walls is not None else ()
            for comp in st.control:
                if comp in replaced:
                    problems.append((f"{where}.control.{comp}",
                                     f"the walls bound the {'yz'[dim - 2]} axis and replace {', '.join(replaced)}: "
                                     f"remove control.{comp} (control the walls with {where}.walls)"))
                elif comp not in comps:
                    # the hint names the transpose only where it exists (2D has no zx -> xz to offer)
                    if len(comp) == 2 and comp[::-1] in comps and AXIS[comp[0]] > AXIS[comp[1]]:
                        problems.append((f"{where}.control.{comp}",
                                         f"'{comp}' is a lower-triangular component; h is kept upper "
                                         f"triangular (rigid rotation removed): control {comp[1] + comp[0]} "
                                         "instead"))
                    else:
                        problems.append((f"{where}.control.{comp}",
                                         f"unknown component '{comp}' in {dim}D: use {', '.join(comps)}"))
            for comp in comps:
                if comp not in st.control and comp not in replaced:
                    problems.append((f"{where}.control.{comp}",
                                     f"missing: every component ({', '.join(comps)}) needs stress = ... or "
                                     "strain_rate = ... (no silent default)"))
            for comp, c in st.control.items():
                if isinstance(c, StressControl) and len(comp) == 2 and comp[0] == comp[1] and c.stress < 0:
                    problems.append((f"{where}.control.{comp}.stress",
                                     f"{c.stress} < 0: cohesionless rigid grains cannot carry a tensile "
                                     "normal stress (compression is positive)"))
            problems += _check_until(st, where, tuple(c for c in comps if c not in replaced))
            problems += _check_stage_walls(st, where, dim, self.walls is not None)
        problems += _check_walls(self)
        if problems:
            raise CaseError(problems)
        return self

    # ---- convenience used by the layers above
    @property
    def dim(self) -> int:
        return self.simulation.dimension

    def stage_name(self, k: int) -> str:
        return self.stages[k].name or f"stage{k}"

    def stage_solver(self, k: int) -> Solver:
        """The solver settings of stage k: the case's [solver], with the keys the stage's solver table sets."""
        st = self.stages[k].solver
        return self.solver if st is None else _merged_solver(self.solver, st)


def _merged_solver(base: Solver, stage: StageSolver) -> Solver:
    """base with the keys that stage sets replaced, validated as a [solver] table (raises ValidationError)."""
    data = base.model_dump()
    data.update(stage.model_dump(exclude_none=True))
    return Solver.model_validate(data)


def _check_stage_walls(st: Stage, where: str, dim: int, walls: bool) -> list[tuple[str, str]]:
    if st.walls is None:
        return []
    if not walls:
        return [(f"{where}.walls", "this case has no [walls] table: add one, or remove the stage's walls")]
    probs = []
    for name in WALL_NAMES:
        m = getattr(st.walls, name)
        if isinstance(m.normal, WallStress) and m.normal.stress < 0:
            probs.append((f"{where}.walls.{name}.normal.stress",
                          f"{m.normal.stress} < 0: cohesionless rigid grains cannot pull a wall (compression is "
                          "positive)"))
        if dim == 2 and m.y is not None:
            probs.append((f"{where}.walls.{name}.y", "in 2D the walls bound y: their tangential axis is x "
                                                     "(use normal and x)"))
    return probs


def _check_walls(case) -> list[tuple[str, str]]:
    """The [walls] rules that need the rest of the case (walls.gap / cell / solver / gravity)."""
    dim = case.simulation.dimension
    probs = []
    g = case.simulation.gravity
    if g is not None:
        if len(g) != dim:
            probs.append(("simulation.gravity", f"needs {dim} entries in {dim}D (one per axis), got {len(g)}"))
        if case.walls is None:
            probs.append(("simulation.gravity", "a fully periodic cell has nothing to hold the weight: gravity "
                                                "needs [walls]"))
    if case.walls is None:
        return probs
    if case.cell.h is not None and len(case.cell.h) == dim and all(len(r) == dim for r in case.cell.h):
        hb = case.cell.h
        off = [(r, c) for r in range(dim) for c in range(r + 1, dim) if (r == dim - 1 or c == dim - 1)
               and hb[r][c] != 0.0]
        if off:
            probs.append(("cell.h", "with [walls] the bounded (last) axis is not tilted: h entries "
                                    + ", ".join(f"[{r}][{c}]" for r, c in off) + " must be 0"))
    sv = case.solver
    if sv.threads != 1:
        probs.append(("solver.threads", "the strip-parallel sweep does not take walls yet: use 1"))
    # the case's [solver] and every stage's own solver table (stages.k.solver)
    tables = [("solver", sv)] + [(f"stages.{k}.solver", st.solver) for k, st in enumerate(case.stages)
                                 if st.solver is not None]
    for where, t in tables:
        if t.method not in (None, "nlgs"):
            probs.append((f"{where}.method", f"'{t.method}' does not take walls yet: use 'nlgs'"))
        if t.overlap_correction not in (None, "velocity"):
            probs.append((f"{where}.overlap_correction", "the position correction does not take walls yet: use "
                                                         "'velocity'"))
    if case.particles.from_ is not None:
        probs.append(("particles.from", "a case with [walls] starts from a generated sample (a saved state "
                                        "holds no walls yet): give particles.count and cell.*"))
    return probs


def _check_h(h, dim) -> list[tuple[str, str]]:
    if len(h) != dim or any(len(row) != dim for row in h):
        example = "[[Lx, 0.0], [0.0, Ly]]" if dim == 2 else "[[Lx, 0.0, 0.0], [0.0, Ly, 0.0], [0.0, 0.0, Lz]]"
        return [("cell.h", f"must be a {dim}x{dim} matrix (rows) in {dim}D, e.g. {example}")]
    probs = []
    for r in range(dim):
        for c in range(r):
            if h[r][c] != 0.0:
                probs.append(("cell.h", f"h[{r}][{c}] = {h[r][c]}: h must be upper triangular (columns are "
                                         "the basis vectors; rigid rotation is removed)"))
    for r in range(dim):
        if h[r][r] <= 0:
            probs.append(("cell.h", f"diagonal h[{r}][{r}] = {h[r][r]} must be > 0"))
    return probs


def _check_until(st: Stage, where: str, comps) -> list[tuple[str, str]]:
    u = st.until
    probs = []
    strains = u.strains()
    conds = [u.time, u.steps, u.max_time, u.max_steps]
    if not (any(c is not None for c in conds) or strains or u.equilibrium):
        return [(f"{where}.until", "no end condition: give time, steps, strain_<kl>, or equilibrium "
                                   "(with max_time or max_steps)")]
    if not (u.time is not None or u.steps is not None or strains or u.equilibrium):
        return [(f"{where}.until", "only a safety limit (max_time / max_steps) is given: reaching it reports a "
                                   "stage that missed its condition (exit 3); use time = ... or steps = ... for a "
                                   "stage of fixed length")]
    needs_limit = []
    if u.equilibrium:
        needs_limit.append("equilibrium")
    for comp, target in strains.items():
        if comp not in comps:
            dim = 2 if len(comps) == 3 else 3
            probs.append((f"{where}.until.strain_{comp}", f"no component {comp} in {dim}D: use "
                                                           + ", ".join(f"strain_{c}" for c in comps)))
            continue
        ctrl = st.control.get(comp)
        if isinstance(ctrl, StrainRateControl):
            rate = ctrl.strain_rate
            diag = comp[0] == comp[1]
            if target == 0:
                probs.append((f"{where}.until.strain_{comp}", "a target strain of 0 is reached at once"))
            elif rate == 0 or (rate > 0) != (target > 0):
                probs.append((f"{where}.until.strain_{comp}",
                              f"never reached: control.{comp}.strain_rate = {rate} drives the strain "
                              f"{'away from' if rate else 'nowhere near'} {target}"))
            elif diag and target <= -1:
                probs.append((f"{where}.until.strain_{comp}",
                              f"{target} <= -1 is unreachable (the cell length would vanish)"))
        else:
            needs_limit.append(f"strain_{comp} (stress-controlled)")
    hard_limit = any(c is not None for c in (u.time, u.steps, u.max_time, u.max_steps))
    reachable_strain = any(
        isinstance(st.control.get(c), StrainRateControl) for c in strains
    )
    if needs_limit and not hard_limit and not reachable_strain:
        probs.append((f"{where}.until",
                      f"{', '.join(needs_limit)} might never be reached: add a safety limit max_time = ... "
                      "or max_steps = ..."))
    return probs


# --------------------------------------------------------------------------- loading
def _loc(loc: tuple) -> str:
    parts = []
    # drop the tag that a discriminated union inserts (control.xy.stress.stress -> control.xy.stress)
    loc = tuple(p for k, p in enumerate(loc)
                if not (p in ("stress", "strain_rate") and k + 1 < len(loc) and loc[k + 1] == p))
    for p in loc:
        if isinstance(p, int):
            parts.append(str(p))
        elif p in ("StressControl", "StrainRateControl", "function-after[_order(), Uniform]"):
            continue
        elif isinstance(p, str) and (p.startswith("function-") or p in ("mono", "uniform", "bidisperse",
                                                                          "lognormal", "literal['auto']",
                                                                          "float", "int", "str", "bool",
                                                                          "constrained-float")):
            continue
        else:
            parts.append("from" if p == "from_" else str(p))
    return ".".join(parts)


_TYPE_WORDS = {"dict_type": "must be a table", "model_type": "must be a table", "list_type": "must be a list",
               "model_attributes_type": "must be a table",
               "float_type": "must be a number", "int_type": "must be an integer", "bool_type": "must be true or false",
               "string_type": "must be a string", "finite_number": "must be a finite number (not nan or inf)",
               "int_from_float": "must be an integer"}


def _plain_rule(msg: str, kind: str) -> str:
    """pydantic's 'Input should be ...' as a rule on the key: 'must be ...'."""
    if kind in _TYPE_WORDS:
        return _TYPE_WORDS[kind]
    if msg.startswith("Input should be "):
        return "must be " + msg[len("Input should be "):]
    return msg


def _describe_input(value) -> str:
    """A short description of the offending TOML value for an error message."""
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, list):
        return "a list"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        text = value if len(value) <= 40 else value[:37] + "..."
        return f"the string {text!r}"
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _members(ann) -> list:
    """The alternatives of an annotation, with Annotated, Optional and unions taken apart."""
    while get_origin(ann) is Annotated:
        ann = get_args(ann)[0]
    if get_origin(ann) in (Union, UnionType):
        return [m for a in get_args(ann) if a is not type(None) for m in _members(a)]
    return [ann]


def _model_at(loc: tuple) -> type[BaseModel] | None:
    """The model class of the table at pydantic location ``loc`` (field names, list indices and the tags of
    discriminated unions, as in ``ValidationError.errors()``), or None where the table is not a model."""
    cands: list = [Case]
    for part in loc:
        models = [m for m in cands if isinstance(m, type) and issubclass(m, BaseModel)]
        nxt: list = []
        if isinstance(part, str) and len(models) > 1:   # a union tag: radius 'uniform', ...
            nxt = [m for m in models if part in (m.__name__, *_literal_tags(m))]
        if not nxt:
            for m in cands:
                origin = get_origin(m)
                if isinstance(part, int) and origin is list:
                    nxt += _members(get_args(m)[0])
                elif isinstance(part, str) and origin is dict:
                    nxt += _members(get_args(m)[1])
                elif isinstance(part, str) and m in models:
                    f = next((f for n, f in m.model_fields.items() if part in (n, f.alias)), None)
                    if f is not None:
                        nxt += _members(f.annotation)
        if not nxt:
            return None
        cands = [m for c in nxt for m in _members(c)]
    models = [m for m in cands if isinstance(m, type) and issubclass(m, BaseModel)]
    return models[0] if len(models) == 1 else None


def _literal_tags(model: type[BaseModel]) -> tuple:
    f = model.model_fields.get("distribution")
    return get_args(f.annotation) if f is not None and get_origin(f.annotation) is Literal else ()


def _keys(model: type[BaseModel]) -> list[str]:
    return [f.alias or n for n, f in model.model_fields.items()]


def _did_you_mean(raw_loc: tuple, value) -> str:
    """'; did you mean `cell.mass`?' for an unknown key: the closest valid key at that level (difflib), and,
    when the unknown key holds a table of one key (``--set cel.mass=1``), the closest key inside it; else
    the valid keys at that level."""
    model = _model_at(raw_loc[:-1])
    key = raw_loc[-1]
    if model is None or not isinstance(key, str):
        return ""
    valid = _keys(model)
    close = _closest(key, valid)
    if close is None:
        return f"; the keys here are {', '.join(valid)}"
    path = [p for p in (_loc(raw_loc[:-1]), close) if p]
    inner = _model_at((*raw_loc[:-1], close))
    if inner is not None and isinstance(value, dict) and len(value) == 1:
        sub = _closest(str(next(iter(value))), _keys(inner))
        if sub is not None:
            path.append(sub)
    return f"; did you mean `{'.'.join(path)}`?"


def _closest(key: str, valid: list[str]) -> str | None:
    """The valid key closest to ``key``: difflib's ratio >= 0.6 (ties: the longer common prefix, then the
    schema's order), or the only valid key that ``key`` (3 characters or more) begins."""
    import difflib

    scored = [(difflib.SequenceMatcher(None, key, v).ratio(), len(os.path.commonprefix([key, v])), -k, v)
              for k, v in enumerate(valid)]
    best = max((t for t in scored if t[0] >= 0.6), default=None)
    if best is not None:
        return best[3]
    starts = [v for v in valid if len(key) >= 3 and v.startswith(key)]
    return starts[0] if len(starts) == 1 else None


def _pydantic_problems(err: ValidationError) -> list[tuple[str, str]]:
    problems = []
    seen = set()
    for e in err.errors(include_url=False):
        loc = _loc(e["loc"])
        msg = e["msg"]
        if e["type"] == "extra_forbidden":
            msg = "unknown key (typo?): not part of the case schema" + _did_you_mean(tuple(e["loc"]), e.get("input"))
        elif e["type"] == "missing":
            msg = "required key is missing"
        elif msg.startswith("Value error, "):
            msg = msg[len("Value error, "):]
        elif e["type"] == "union_tag_invalid":
            c = e.get("ctx") or {}
            msg = f"distribution must be one of {c.get('expected_tags', '?')} (got {c.get('tag')!r})"
        elif e["type"] == "union_tag_not_found":
            msg = "needs a 'distribution' key (mono, uniform, bidisperse or lognormal)"
        elif "input" in e and not (e["type"] == "literal_error" and "auto" in msg):
            msg = _plain_rule(msg, e["type"]) + f" (got {_describe_input(e['input'])})"
        ctx = e.get("ctx") or {}
        if "error" in ctx and isinstance(ctx["error"], CaseError):
            for p in ctx["error"].problems:
                if p not in seen:
                    seen.add(p)
                    problems.append(p)
            continue
        if e["type"] in ("literal_error",) and "auto" in msg:
            msg = "must be 'auto' or a positive number"
        key = (loc, msg)
        if key not in seen:
            seen.add(key)
            problems.append(key)
    # a union of 'auto' and a number reports two errors for one value: keep the clearer one
    by_loc: dict[str, list[str]] = {}
    for loc, msg in problems:
        by_loc.setdefault(loc, []).append(msg)
    out = []
    for loc, msgs in by_loc.items():
        if any("'auto' or a positive number" in m for m in msgs):
            # a number that breaks a bound says which ('auto' or a number in [0, 1): "must be less than 1")
            bounds = [m for m in msgs if m.startswith("must be ") and "'auto'" not in m
                      and not m.startswith(_TYPE_WORDS["float_type"])]
            out.append((loc, "must be 'auto' or a number that is " + bounds[0][len("must be "):] if bounds
                        else "must be 'auto' or a positive number"))
        else:
            out.extend((loc, m) for m in msgs)
    return out


def parse_toml_text(text: str, source: str = "<case>") -> dict:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise CaseError([("", f"{source}: TOML syntax error: {e}")]) from None


def read_case_dict(path: str | os.PathLike) -> dict:
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CaseError([("", f"case file not found: {p}")]) from None
    except (OSError, UnicodeDecodeError) as e:
        raise CaseError([("", f"cannot read case file {p}: {e}")]) from None
    return parse_toml_text(text, str(p))


def case_from_dict(data: dict) -> Case:
    try:
        return Case.model_validate(data)
    except ValidationError as e:
        raise CaseError(_pydantic_problems(e)) from None
    except CaseError:
        raise


def load_case(path: str | os.PathLike, overrides: list[str] | None = None) -> Case:
    """Read, override (``key.path=value`` strings, values parsed as TOML) and validate a case."""
    data = read_case_dict(path)
    if overrides:
        apply_overrides(data, overrides)
    case = case_from_dict(data)
    return case


def apply_overrides(data: dict, overrides: list[str]) -> dict:
    """Apply ``a.b.0.c=value`` overrides in place; the value is parsed as a TOML value."""
    problems = []
    for ov in overrides:
        if "=" not in ov:
            problems.append((ov, "an override is key.path=value (value in TOML syntax)"))
            continue
        key, raw = ov.split("=", 1)
        key = key.strip()
        try:
            value = tomllib.loads(f"v = {raw.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            # a bare word is taken as a string (--set output.directory=runs/a)
            value = raw.strip()
        parts = key.split(".")
        node: Any = data
        try:
            for part in parts[:-1]:
                if isinstance(node, list):
                    node = node[int(part)]
                else:
                    if part not in node:
                        node[part] = {}
                    node = node[part]
            last = parts[-1]
            if isinstance(node, list):
                node[int(last)] = value
            elif isinstance(node, dict):
                node[last] = value
            else:
                raise TypeError
        except (ValueError, IndexError, TypeError, KeyError):
            problems.append((key, f"--set {ov}: no such place in the case (lists are 0-based: stages.0...)"))
    if problems:
        raise CaseError(problems)
    return data


def resolved_dict(case: Case) -> dict:
    """The case with every default made explicit, ready for tomli-w (no None: TOML has no null)."""
    return _drop_none(case.model_dump(mode="json", by_alias=True))


def _drop_none(x):
    if isinstance(x, dict):
        return {k: _drop_none(v) for k, v in x.items() if v is not None}
    if isinstance(x, list):
        return [_drop_none(v) for v in x]
    return x


def dump_resolved(case: Case, path: str | os.PathLike, header: str = "") -> None:
    import tomli_w

    text = tomli_w.dumps(resolved_dict(case))
    Path(path).write_text(header + text, encoding="utf-8")
