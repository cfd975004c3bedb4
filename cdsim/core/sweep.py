"""The nonlinear Gauss-Seidel solve (seed §2.4, §4): one outer loop with one stopping rule, over the
d-specialised sweeps.

Why specialised sweeps: the sweep is the hot loop (25-35 ns per contact update in 2D). The generic reference
sweep (contact.sweep_reference: the helpers of contact.py, small loops over d unrolled through the dimension
tag, (d,) work arrays) ran 1.2x slower than these on captured 2D and 3D shear problems (N ~ 2000 contacts,
400 sweeps, alternating runs in one process; 8-16x slower before the loops had a compile-time length); the
sweeps here hold the frame, the relative velocity and the impulse change in scalars. They call the same local solution
(contact.local_solve / normal_update) and the same cell-body update (cellbody.absorb) as the reference sweep
contact.sweep_reference, and tests/test_core_reference.py asserts that they agree with it.

Sweep contract (sweep_2d, sweep_3d, contact.sweep_reference): one Gauss-Seidel pass over the contacts
perm[q] (or q when perm is empty) for q in range(q0, q1, dq); each contact gets the exact local solution with
the current velocities, applied at once to the grains and, when the cell has stress-controlled components,
to the cell (one more body of the sweep). tangential = False (mu = 0 scenes) skips u_t, W_tt and rotations.
Mutates C.P, v, w, cell.hdot, cell.hdot_raw. Returns (sum of squared impulse changes, largest squared change,
sum of P_n, number of contacts with P_n > 0). The projections are branch-free min/max: measured 2x faster
than if/else where half the contacts open (unpredictable branches).

Compile scope (a scene pays only for what it uses): solve selects its variant by argument TYPES that numba
resolves when it compiles, never by run-time values: the kernel by the dimension tag's length (specialised, an
overload) or by reference None / not None (sweep_with), the parallel block sweep by bstart None / not None,
symmetric sweeps by symmetric None / not None (numba prunes `is None` branches on arguments before typing).
So the compiled 2D serial solve holds sweep_2d alone, and every variant is one more cached signature of the
same functions (tests/test_jit_scope.py). Run-time alternatives do not do this: a run-time int or bool
compiles every branch, numba.literally still types every branch on a cold cache, and a jitted function passed
as an argument makes the caller miss the on-disk cache in every new process (numba 0.68).
"""

import math

import numba
import numpy as np
from numba.core import types
from numba.core.errors import TypingError
from numba.extending import overload

from cdsim.core import cellbody, jit, pjit
from cdsim.core.anderson import begin as anderson_begin
from cdsim.core.anderson import extrapolate as anderson_extrapolate
from cdsim.core.anderson import extrapolate_blocks as anderson_extrapolate_blocks
from cdsim.core.anderson import finish as anderson_finish
from cdsim.core.bodies import axis_inv_mass, friction_of
from cdsim.core.contact import (
    local_solve,
    normal_update,
    overlap_excess,
    scaled_residual,
    sweep_reference,
    velocity_residual_rms,
)


@jit
def sweep_2d(q0, q1, dq, perm, C, v, w, inv_m, inv_I, cell, mu, relax, tangential):
    """Disks: see the module docstring."""
    dsq = 0.0
    dmax = 0.0
    sum_pn = 0.0
    n_pos = 0
    cell_on = cell.comps.shape[0] > 0
    use_perm = perm.shape[0] > 0
    hd = cell.hdot
    # the cell velocity in scalars, reloaded only after the cell absorbed an impulse: read from the array at
    # every contact it cost a few percent (the compiler cannot rule out aliasing with v and w)
    h00 = hd[0, 0]
    h01 = hd[0, 1]
    h11 = hd[1, 1]
    F = C.frame
    ds = C.ds
    P = C.P
    tg = C.target
    for q in range(q0, q1, dq):
        k = perm[q] if use_perm else q
        i = C.i[k]
        j = C.j[k]
        nx = F[k, 0, 0]
        ny = F[k, 0, 1]
        # t = z x n, as the narrow phase set it (contact.fresh_tangent): recomputed, not loaded
        tx = -ny
        ty = nx
        ddx = ds[k, 0]
        ddy = ds[k, 1]
        dvx = v[j, 0] - v[i, 0] + h00 * ddx + h01 * ddy
        dvy = v[j, 1] - v[i, 1] + h11 * ddy
        un = dvx * nx + dvy * ny
        pn0 = P[k, 0]
        if tangential:
            ut = dvx * tx + dvy * ty - (C.ri[k] * w[i, 2] + C.rj[k] * w[j, 2])
            pt0 = P[k, 1]
            pn, pt, _ = local_solve(pn0, pt0, 0.0, un, ut, 0.0, tg[k, 0], tg[k, 1], 0.0, C.wn[k], C.wt[k],
                                    friction_of(mu, k), relax)
            P[k, 1] = pt
            dpt = pt - pt0
        else:
            pn = normal_update(pn0, un, tg[k, 0], C.wn[k], relax)
            dpt = 0.0
        P[k, 0] = pn
        sum_pn += pn
        n_pos += pn > 0.0
        dpn = pn - pn0
        ch = dpn * dpn + dpt * dpt
        dsq += ch
        dmax = max(dmax, ch)
        px = dpn * nx + dpt * tx
        py = dpn * ny + dpt * ty
        # (per axis: a wall's imposed degrees of freedom have inverse mass 0; grains: inv_m[j] itself, core/bodies.py)
        imj0 = axis_inv_mass(inv_m, j, 0)
        imj1 = axis_inv_mass(inv_m, j, 1)
        imi0 = axis_inv_mass(inv_m, i, 0)
        imi1 = axis_inv_mass(inv_m, i, 1)
        v[j, 0] += px * imj0
        v[j, 1] += py * imj1
        v[i, 0] -= px * imi0
        v[i, 1] -= py * imi1
        if tangential:
            w[j, 2] -= C.rj[k] * dpt * inv_I[j]
            w[i, 2] -= C.ri[k] * dpt * inv_I[i]
        if cell_on:
            cellbody.absorb(cell, C.J, k, px, py, 0.0)
            h00 = hd[0, 0]
            h01 = hd[0, 1]
            h11 = hd[1, 1]
    return dsq, dmax, sum_pn, n_pos


@jit
def sweep_3d(q0, q1, dq, perm, C, v, w, inv_m, inv_I, cell, mu, relax, tangential):
    """Spheres: see the module docstring (frame rows n, t1, t2 = n x t1; contact.py for the kinematics)."""
    return _sweep_3d_arrays(q0, q1, dq, perm, C.i, C.j, C.frame, C.ds, C.P, C.target, C.ri, C.rj, C.wn, C.wt, C.J,
                            v, w, inv_m, inv_I, cell, mu, relax, tangential)


@jit
def _sweep_3d_arrays(q0, q1, dq, perm, ci, cj, F, ds, P, tg, cri, crj, cwn, cwt, J, v, w, inv_m, inv_I, cell, mu,
                     relax, tangential):
    """sweep_3d on the arrays of C it reads. Why a kernel on arrays: reading them through the Contacts tuple, the
    3D sweep ran at half speed once the tuple had its 15th field (pull, which the sweep does not read: 155 against
    75 ns per update on a captured 10^3-sphere problem, the same iterates bit for bit); probably because numba
    passes the tuple as one aggregate and past some size LLVM no longer keeps its arrays' data pointers and
    strides out of the loop. The 2D sweep was not slowed and reads the tuple as before (the same form on arrays
    measured 0-9 % slower at 10^5 disks, within this VM's noise; not adopted)."""
    dsq = 0.0
    dmax = 0.0
    sum_pn = 0.0
    n_pos = 0
    cell_on = cell.comps.shape[0] > 0
    use_perm = perm.shape[0] > 0
    hd = cell.hdot
    h00, h01, h02, h11, h12, h22 = hd[0, 0], hd[0, 1], hd[0, 2], hd[1, 1], hd[1, 2], hd[2, 2]
    for q in range(q0, q1, dq):
        k = perm[q] if use_perm else q
        i = ci[k]
        j = cj[k]
        nx = F[k, 0, 0]
        ny = F[k, 0, 1]
        nz = F[k, 0, 2]
        d0 = ds[k, 0]
        d1 = ds[k, 1]
        d2 = ds[k, 2]
        dvx = v[j, 0] - v[i, 0] + h00 * d0 + h01 * d1 + h02 * d2
        dvy = v[j, 1] - v[i, 1] + h11 * d1 + h12 * d2
        dvz = v[j, 2] - v[i, 2] + h22 * d2
        un = dvx * nx + dvy * ny + dvz * nz
        pn0 = P[k, 0]
        if tangential:
            ax = F[k, 1, 0]
            ay = F[k, 1, 1]
            az = F[k, 1, 2]
            bx = F[k, 2, 0]
            by = F[k, 2, 1]
            bz = F[k, 2, 2]
            ri = cri[k]
            rj = crj[k]
            ox = ri * w[i, 0] + rj * w[j, 0]
            oy = ri * w[i, 1] + rj * w[j, 1]
            oz = ri * w[i, 2] + rj * w[j, 2]
            ut1 = dvx * ax + dvy * ay + dvz * az - (ox * bx + oy * by + oz * bz)
            ut2 = dvx * bx + dvy * by + dvz * bz + (ox * ax + oy * ay + oz * az)
            p10 = P[k, 1]
            p20 = P[k, 2]
            pn, p1, p2 = local_solve(pn0, p10, p20, un, ut1, ut2, tg[k, 0], tg[k, 1], tg[k, 2], cwn[k],
                                     cwt[k], friction_of(mu, k), relax)
            P[k, 1] = p1
            P[k, 2] = p2
            dp1 = p1 - p10
            dp2 = p2 - p20
        else:
            pn = normal_update(pn0, un, tg[k, 0], cwn[k], relax)
            ax = ay = az = bx = by = bz = 0.0
            ri = rj = 0.0
            dp1 = 0.0
            dp2 = 0.0
        P[k, 0] = pn
        sum_pn += pn
        n_pos += pn > 0.0
        dpn = pn - pn0
        ch = dpn * dpn + dp1 * dp1 + dp2 * dp2
        dsq += ch
        dmax = max(dmax, ch)
        px = dpn * nx + dp1 * ax + dp2 * bx
        py = dpn * ny + dp1 * ay + dp2 * by
        pz = dpn * nz + dp1 * az + dp2 * bz
        imj0 = axis_inv_mass(inv_m, j, 0)
        imj1 = axis_inv_mass(inv_m, j, 1)
        imj2 = axis_inv_mass(inv_m, j, 2)
        imi0 = axis_inv_mass(inv_m, i, 0)
        imi1 = axis_inv_mass(inv_m, i, 1)
        imi2 = axis_inv_mass(inv_m, i, 2)
        v[j, 0] += px * imj0
        v[j, 1] += py * imj1
        v[j, 2] += pz * imj2
        v[i, 0] -= px * imi0
        v[i, 1] -= py * imi1
        v[i, 2] -= pz * imi2
        if tangential:
            # n x dP = dp1 t2 - dp2 t1
            cx = dp1 * bx - dp2 * ax
            cy = dp1 * by - dp2 * ay
            cz = dp1 * bz - dp2 * az
            fj = rj * inv_I[j]
            fi = ri * inv_I[i]
            w[j, 0] -= fj * cx
            w[j, 1] -= fj * cy
            w[j, 2] -= fj * cz
            w[i, 0] -= fi * cx
            w[i, 1] -= fi * cy
            w[i, 2] -= fi * cz
        if cell_on:
            cellbody.absorb(cell, J, k, px, py, pz)
            h00, h01, h02, h11, h12, h22 = hd[0, 0], hd[0, 1], hd[0, 2], hd[1, 1], hd[1, 2], hd[2, 2]
    return dsq, dmax, sum_pn, n_pos


def specialised(dim, q0, q1, dq, perm, C, v, w, inv_m, inv_I, cell, mu, relax, tangential):
    """One sweep with the d-specialised kernel of the dimension tag dim (sweep_2d for a pair, sweep_3d for a
    triple), chosen when numba types the call (the overload below): a 2D kernel contains no 3D sweep. Callable
    from jitted code only."""
    raise NotImplementedError("sweep.specialised is for jitted callers")


@overload(specialised, jit_options={"nogil": True, "fastmath": False, "error_model": "numpy"}, prefer_literal=True)
def _specialised_for(dim, q0, q1, dq, perm, C, v, w, inv_m, inv_I, cell, mu, relax, tangential):
    d = dim.count if isinstance(dim, types.UniTuple) else None
    if d == 2:
        def impl_2d(dim, q0, q1, dq, perm, C, v, w, inv_m, inv_I, cell, mu, relax, tangential):
            return sweep_2d(q0, q1, dq, perm, C, v, w, inv_m, inv_I, cell, mu, relax, tangential)
        return impl_2d
    if d == 3:
        def impl_3d(dim, q0, q1, dq, perm, C, v, w, inv_m, inv_I, cell, mu, relax, tangential):
            return sweep_3d(q0, q1, dq, perm, C, v, w, inv_m, inv_I, cell, mu, relax, tangential)
        return impl_3d
    raise TypingError(f"sweep.specialised: the dimension tag must be a pair or a triple, not {dim}")


@jit
def sweep_with(dim, reference, q0, q1, dq, perm, C, v, w, inv_m, inv_I, cell, mu, relax, tangential):
    """One sweep, the kernel chosen by the TYPES of the arguments, so that a compiled caller contains only the
    kernel it runs: reference None the d-specialised sweep of dim (specialised), anything else (True) the
    generic reference sweep contact.sweep_reference. numba prunes the `is None` branch before typing."""
    if reference is None:
        return specialised(dim, q0, q1, dq, perm, C, v, w, inv_m, inv_I, cell, mu, relax, tangential)
    return sweep_reference(dim, q0, q1, dq, perm, C, v, w, inv_m, inv_I, cell, mu, relax, tangential)


@jit
def sweep(kernel, dim, q0, q1, dq, perm, C, v, w, inv_m, inv_I, cell, mu, relax, tangential):
    """One sweep with a kernel chosen at run time (scripts and benchmarks; the solver selects by type,
    sweep_with): 0 the reference sweep, otherwise (2 / 3: phases.SWEEP_KERNEL) the d-specialised one of dim.
    dim: a tuple of length d (contact.narrow_phase). Compiles both kernels, of this dimension only."""
    if kernel == 0:
        return sweep_reference(dim, q0, q1, dq, perm, C, v, w, inv_m, inv_I, cell, mu, relax, tangential)
    return specialised(dim, q0, q1, dq, perm, C, v, w, inv_m, inv_I, cell, mu, relax, tangential)


#: stopping rules of solve (solver.criterion): the impulse change of the last sweep (quad: rms, max: largest)
#: over the mean normal impulse, or the a-posteriori estimate of the relative impulse error (error_estimate)
#: (residual: the log's residual), or that residual in velocity units against a speed (flow: the Stepper
#: turns solver.tolerance into that speed each step, flow_bound in cdsim/step.py)
RULE_QUAD, RULE_MAX, RULE_ERROR, RULE_RESIDUAL, RULE_FLOW = 0, 1, 2, 3, 4
RULES = {"quad": RULE_QUAD, "max": RULE_MAX, "error": RULE_ERROR, "residual": RULE_RESIDUAL, "flow": RULE_FLOW}
#: the residual rule checks after k sweeps every max(RESIDUAL_CHECK_MIN, k // RESIDUAL_CHECK_DIV) sweeps: a check
#: (contact.scaled_residual) costs about 0.6 sweep, so checking costs under 8 % of the solve
#: the non-growth clause (solver.non_growth; solve: res_prev) never asks for more than this reduction of the warm
#: start's residual velocity (AUTO_REDUCTION_FRICTIONLESS, cdsim/step.py: the reduction that holds frictionless
#: packings, whose residual grows 16-33x from step to step)
REDUCTION_MIN = 0.03
RESIDUAL_CHECK_MIN = 8
RESIDUAL_CHECK_DIV = 10
#: a solve with an overlap bound that has met its rule but not the bound tests it again every
#: max(1, it // GUARD_CHECK_DIV) sweeps
GUARD_CHECK_DIV = 10
#: error_estimate's fit window, as a fraction of the sweeps done, and its smallest length
ERROR_WINDOW = 0.25
ERROR_MIN_WINDOW = 4
#: error_estimate is evaluated every max(1, k // ERROR_CHECK_DIV) sweeps after k sweeps (its cost: one pass over
#: P, under 1 % of the solve; the stop comes at most 1/ERROR_CHECK_DIV of the sweeps late)
ERROR_CHECK_DIV = 16


@jit
def criterion(dsq, dmax, sum_pn, n_pos, use_max):
    """The change-based stopping rules (a robust form of seed eq. 27, which divides by a force that can
    vanish): the rms (use_max False) or largest (True) impulse change of the last sweep over the mean normal
    impulse of the contacts that carry one. Not an error bound: Gauss-Seidel moves ever more slowly as N grows,
    so the same value means a larger error in a larger sample (docs/solver.md)."""
    if n_pos > 0:
        change = math.sqrt(dmax) if use_max else math.sqrt(dsq / n_pos)
        return change / (sum_pn / n_pos)
    return 0.0 if dsq == 0.0 else np.inf


@jit
def impulse_norm(n, P):
    """||P||_2 over the first n contacts (all components)."""
    s = 0.0
    for k in range(n):
        for c in range(P.shape[1]):
            s += P[k, c] * P[k, c]
    return math.sqrt(s)


@jit
def error_estimate(change, k, n, P):
    """A-posteriori estimate of the relative impulse error ||P_k - P*||_2 / ||P_k||_2 after k sweeps, from the
    L2 norms change[j] = ||P_{j+1} - P_j||_2 of the sweeps done (docs/solver.md).

    The error is the sum of the changes still to come. Fit the decay of the change over the last
    m = max(ERROR_MIN_WINDOW, ERROR_WINDOW k) sweeps by a power law c_j ~ j^-beta; its tail is
    sum_{j > k} c_j ~ k c_k / (beta - 1). A power law, not a geometric series, because that is how Gauss-Seidel
    converges on a granular packing before its asymptotic rate sets in (measured: the apparent contraction
    rate 1 - 1/A of the window has A growing like k for thousands of sweeps). On a geometric sequence
    c_j = rho^j the same formula is never below the geometric tail: 1.15 x it when k (1 - rho) >> 1 and
    rho -> 1 (1.7 x for rho = 1/2), 1.6 x at k (1 - rho) = 4, inf below k (1 - rho) ~ 1.2 (too few sweeps to
    tell the decay from a stagnation; tests/test_stopping_rule.py). inf
    when the change did not decay fast enough over the window (beta <= 1: no finite tail, e.g. a stagnating
    frictional solve); 0 when the last sweep changed nothing."""
    m = max(ERROR_MIN_WINDOW, int(ERROR_WINDOW * k))
    if k - 1 - m < 0:
        return np.inf
    c = change[k - 1]
    if c == 0.0:
        return 0.0
    c0 = change[k - 1 - m]
    if not c < c0:
        return np.inf
    beta = math.log(c0 / c) / math.log(k / (k - m))
    if beta <= 1.0:
        return np.inf
    norm = impulse_norm(n, P)
    return k * c / ((beta - 1.0) * norm)


@pjit
def sweep_blocks(dim, reference, bstart, nblocks, part, perm, C, v, w, inv_m, inv_I, cell, mu, relax, tangential):
    """One block-parallel sweep: the strip blocks of strip_blocks swept concurrently (prange), then the
    interface contacts serially. Its own parallel kernel, so that the serial solve is not compiled with
    parallel=True (measured 0-12 % per sweep and a longer cold JIT), and compiled only by a solve that is given
    blocks (solve). reference: as in sweep_with.

    Without a stress-controlled cell the blocks touch disjoint grains and this is an exact Gauss-Seidel sweep
    over perm. With one, the cell is a body that every contact moves: each block sweeps with its own copy of
    the cell, started from the cell's rate at the start of the sweep, so a block sees its own contacts'
    impulses on the cell at once (Gauss-Seidel) and the other blocks' at the end of the parallel part, when
    the copies' changes are summed into the cell in block order (Jacobi across blocks; deterministic for a
    given thread count); the interface contacts then see the summed cell. Not the serial iterates, the same
    fixed point."""
    cell_on = cell.comps.shape[0] > 0
    # the strips' copies of the cell, only when it is a body of the sweep (no allocation per sweep otherwise)
    raw0, hd_b, raw_b = cellbody.strip_copies(cell, nblocks)
    for b in numba.prange(nblocks):
        if cell_on:
            cb = cellbody.strip_copy(cell, hd_b, raw_b, b)
            r0, r1, r2, r3 = sweep_with(dim, reference, bstart[b], bstart[b + 1], 1, perm, C, v, w, inv_m, inv_I,
                                        cb, mu, relax, tangential)
        else:
            r0, r1, r2, r3 = sweep_with(dim, reference, bstart[b], bstart[b + 1], 1, perm, C, v, w, inv_m, inv_I,
                                        cell, mu, relax, tangential)
        part[b, 0] = r0
        part[b, 1] = r1
        part[b, 2] = r2
        part[b, 3] = r3
    if cell_on:
        cellbody.merge_strip_copies(cell, raw0, raw_b, nblocks)
    dsq, dmax, sum_pn, n_pos = sweep_with(dim, reference, bstart[nblocks], bstart[nblocks + 1], 1, perm, C, v, w,
                                          inv_m, inv_I, cell, mu, relax, tangential)
    for b in range(nblocks):  # fixed order: deterministic
        dsq += part[b, 0]
        dmax = max(dmax, part[b, 1])
        sum_pn += part[b, 2]
        n_pos += int(part[b, 3])
    return dsq, dmax, sum_pn, n_pos


@jit
def solve(n, dim, reference, perm, symmetric, bstart, nblocks, part, C, v, w, inv_m, inv_I, cell, mu, relax,
          tangential, tol, min_it, max_it, rule, dt=0.0, bound=np.inf, anderson=None, reduction=0.0,
          res_floor=0.0, res_prev=np.inf):
    """Nonlinear Gauss-Seidel to convergence: mutates C.P, v, w, cell.hdot, cell.hdot_raw.

    The variant is chosen by the TYPES of three arguments, which numba resolves when it compiles solve (dead
    branches on `is None` are pruned before typing): a compiled solve contains only the sweeps it runs, and
    each signature is cached on disk like any other (cdsim/warmup.py compiles those a run uses).
      reference  None: the d-specialised sweep of dim (sweep_2d / sweep_3d); True: contact.sweep_reference
      symmetric  None: forward sweeps in the order perm (empty: the contact order); True: alternately
                 forward and backward (symmetric Gauss-Seidel)
      bstart     None: serial; an int64 array (nblocks + 2,) of strip_blocks: the strip blocks are swept
                 concurrently, then the interface contacts serially (sweep_blocks, forward only): without a
                 stress-controlled cell every sweep is still an exact Gauss-Seidel sweep, so the iterates equal
                 the serial ones over perm bit for bit, for any thread count; with one, each block sweeps with
                 its own copy of the cell, summed after the blocks (another iteration, the same fixed point).
                 part (nblocks, 4) is work space; nblocks and part are unused when bstart is None.
    rule: RULE_QUAD / RULE_MAX (criterion, every sweep), RULE_ERROR (error_estimate, every
    max(1, it // ERROR_CHECK_DIV) sweeps), RULE_RESIDUAL (contact.scaled_residual: the log's residual, after
    the first sweep and then every max(RESIDUAL_CHECK_MIN, it // RESIDUAL_CHECK_DIV) sweeps) or RULE_FLOW (the
    residual in velocity units, contact.velocity_residual_rms, on the same schedule; tol is then a speed). Stops
    after at least min_it sweeps when the rule's value < tol (flow: <= tol, so that a zero bound is met by a
    problem that is solved exactly).
    bound: the overlap allowance [m] (inf: none). With a finite bound a solve that meets its rule stops only
    once no end-of-step overlap passes it (contact.overlap_excess); otherwise it sweeps on, testing the bound
    again every max(1, it // GUARD_CHECK_DIV) sweeps, up to max_it: a solve that stops before max_it has met
    both. The pull-back of the contact law (set_targets) aims PULL_BACK_FRACTION of the bound deep, so a
    solution that meets the rule leaves every contact room below it: the bound costs sweeps only where the
    rule's tolerance leaves a contact that far off. `converged` is the rule's: a solve that met the rule but
    not yet the bound at max_it counts as converged, its end-of-step overlap (the log's max_overlap) shows the
    excess.
    reduction, res_floor: the reduction condition (solver.reduction; 0: off): a solve that meets its rule (and its
    bound) stops only once its residual velocity (contact.velocity_residual_rms, the flow rule's measure) is at most
    max(reduction x that of the warm-started iterate, res_floor [m/s]), tested on the bound's schedule (every
    max(RESIDUAL_CHECK_MIN, it // RESIDUAL_CHECK_DIV) sweeps while it fails). Without it the error of a
    warm-started solve of a packing at rest grows from step to step (the velocity error a step leaves stays in the
    grains, and the next warm start re-applies the impulse error that made it), unseen by the change rule until it
    reaches the rule's level (docs/solver.md, "The reduction condition"). Like the bound, counted as converged
    when the rule was met by max_it.
    res_prev [m/s]: the non-growth clause (solver.non_growth; inf: off): the target is also at most res_prev (the
    residual velocity the previous step's solve ended with), but never below min(REDUCTION_MIN, reduction) x that
    of the warm start: max(min(reduction x r0, res_prev), min(REDUCTION_MIN, reduction) x r0, res_floor). A fixed
    reduction keeps the error bounded only while it times the growth of the residual from one step's end to the
    next warm start is below 1, and that growth rises with the time step (docs/solver.md, "The non-growth
    clause").
    anderson: None, or an anderson.AndersonWork: Anderson acceleration (cdsim/core/anderson.py): after
    anderson.state[5] plain sweeps, one extrapolation every anderson.state[3] sweeps that did not stop the solve
    (the rules are checked on the swept iterate first; not with RULE_ERROR, whose estimate assumes Gauss-Seidel's
    own decay); with bstart, the strip-parallel extrapolation (anderson.extrapolate_blocks).
    Returns (iterations, converged, the rule's last value).
    """
    it = 0
    guard_next = 0
    rule_met = False
    crit = np.inf
    converged = False
    if n == 0:
        return 0, True, 0.0
    # the reduction condition: a solve that meets its rule stops only once its residual velocity
    # (velocity_residual_rms) is at most max(reduction * the warm start's, res_floor)
    res_target = np.inf
    if reduction > 0.0:
        res_start = velocity_residual_rms(dim, n, C, mu, v, w, cell.hdot)
        res_target = reduction * res_start
        if res_prev < np.inf:
            res_target = max(min(res_target, res_prev), min(REDUCTION_MIN, reduction) * res_start)
        res_target = max(res_target, res_floor)
    guarded = bound < np.inf or res_target < np.inf
    change = np.empty(max_it if rule == RULE_ERROR else 0)
    next_check = ERROR_MIN_WINDOW + 1 if rule == RULE_ERROR else 1
    nc = C.P.shape[1] if tangential else 1
    period = 1
    start = 0
    if anderson is not None:
        anderson.state[4] = 0   # no extrapolation yet (finish does nothing for a solve that stops before start)
        period = anderson.state[3]
        start = anderson.state[5]
        if start == 0:
            anderson_begin(n, nc, C.P, v, w, cell, anderson)
    while it < max_it:
        if bstart is not None:
            dsq, dmax, sum_pn, n_pos = sweep_blocks(dim, reference, bstart, nblocks, part, perm, C, v, w, inv_m,
                                                    inv_I, cell, mu, relax, tangential)
        elif symmetric is None:
            dsq, dmax, sum_pn, n_pos = sweep_with(dim, reference, 0, n, 1, perm, C, v, w, inv_m, inv_I, cell, mu,
                                                  relax, tangential)
        else:
            # one call site, so one compiled sweep for both directions (q0, q1, dq typed int64)
            if it % 2 == 1:
                q0, q1, dq = n - 1, -1, -1
            else:
                q0, q1, dq = 0, n, 1
            dsq, dmax, sum_pn, n_pos = sweep_with(dim, reference, q0, q1, dq, perm, C, v, w, inv_m, inv_I, cell,
                                                  mu, relax, tangential)
        it += 1
        check = True
        if rule == RULE_ERROR:
            change[it - 1] = math.sqrt(dsq)
            if it < next_check:
                check = False
            else:
                next_check = it + max(1, it // ERROR_CHECK_DIV)
                crit = error_estimate(change, it, n, C.P)
        elif rule == RULE_RESIDUAL:
            if it < next_check:
                check = False
            else:
                next_check = it + max(RESIDUAL_CHECK_MIN, it // RESIDUAL_CHECK_DIV)
                crit = scaled_residual(dim, n, C, mu, v, w, cell.hdot)
        elif rule == RULE_FLOW:
            if it < next_check:
                check = False
            else:
                next_check = it + max(RESIDUAL_CHECK_MIN, it // RESIDUAL_CHECK_DIV)
                crit = velocity_residual_rms(dim, n, C, mu, v, w, cell.hdot)
        else:
            crit = criterion(dsq, dmax, sum_pn, n_pos, rule == RULE_MAX)
        if check:
            if it >= min_it and (crit < tol or rule == RULE_FLOW and crit <= tol):
                if guarded:
                    rule_met = True
                    if it >= guard_next:
                        # (the flow rule's crit is that residual of this very iterate: not computed twice)
                        if res_target < np.inf and (crit if rule == RULE_FLOW else velocity_residual_rms(
                                dim, n, C, mu, v, w, cell.hdot)) > res_target:
                            guard_next = it + max(RESIDUAL_CHECK_MIN, it // RESIDUAL_CHECK_DIV)
                        elif bound < np.inf and overlap_excess(dim, n, C, v, w, cell.hdot, dt, bound) > 0.0:
                            guard_next = it + max(1, it // GUARD_CHECK_DIV)
                        else:
                            converged = True
                            break
                else:
                    converged = True
                    break
            else:
                rule_met = False
        # (not after the last sweep: a solve stopped by max_it returns a swept iterate, the one its rule and its
        # residual were measured on, never an unswept extrapolation)
        if anderson is not None and start <= it < max_it:
            if it == start:
                anderson_begin(n, nc, C.P, v, w, cell, anderson)
            elif (it - start) % period == 0:
                if bstart is not None:
                    anderson_extrapolate_blocks(dim, n, nc, C, v, w, inv_m, inv_I, cell, mu, anderson, perm, bstart,
                                                nblocks)
                else:
                    anderson_extrapolate(dim, n, nc, C, v, w, inv_m, inv_I, cell, mu, anderson)
    if anderson is not None:
        anderson_finish(dim, n, nc, C, v, w, inv_m, inv_I, cell, anderson)
    # a solve that met its rule but not the bound by max_it counts as converged (the rule is what `converged`
    # means; its end-of-step overlap, the log's max_overlap, shows by how much it missed the bound)
    return it, converged or rule_met, crit


@jit
def strip_blocks(n, ci, cj, s, nblocks, perm, bstart):
    """Order the n contacts for the block-parallel sweep: block b (< nblocks) holds the contacts whose two
    grains both lie in the reduced strip b/nblocks <= s_x < (b+1)/nblocks, block nblocks the others
    (interface). Blocks touch disjoint grains, so sweeping them concurrently is an exact Gauss-Seidel sweep
    in the order (block 0, ..., block nblocks-1, interface). Stable (original order inside a block).
    Mutates perm (n,) and bstart (nblocks + 2,). Returns the number of interface contacts."""
    for b in range(nblocks + 2):
        bstart[b] = 0
    for k in range(n):
        a = min(int(s[ci[k], 0] * nblocks), nblocks - 1)
        c = min(int(s[cj[k], 0] * nblocks), nblocks - 1)
        key = a if a == c else nblocks
        bstart[key + 1] += 1
    for b in range(nblocks + 1):
        bstart[b + 1] += bstart[b]
    fill = bstart[:nblocks + 1].copy()
    for k in range(n):
        a = min(int(s[ci[k], 0] * nblocks), nblocks - 1)
        c = min(int(s[cj[k], 0] * nblocks), nblocks - 1)
        key = a if a == c else nblocks
        perm[fill[key]] = k
        fill[key] += 1
    return bstart[nblocks + 1] - bstart[nblocks]
