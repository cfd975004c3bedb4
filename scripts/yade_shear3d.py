"""YADE side of the cdsim/YADE 3D side by side (scripts/yade_compare.py launches it; run INSIDE yade).

    yade -n -x -j1 scripts/yade_shear3d.py GAS=gas.txt OUT=prefix [INERTIAL=1e-3,1e-2 GAMMA=1.0 ...]
    yade -n -x -j1 scripts/yade_shear3d.py MODE=probe OUT=probe.json

Every parameter is KEY=VALUE after the script name (defaults in PARAMS below).

MODE=run
  The gas (radii, centres, cell) comes from a text file written by yade_compare.py from cdsim's own
  generator (cdsim.generate.generate_sample), so both codes start from the same state:
      line 1   "# ..." comment
      line 2   "h hxx hxy hxz hyx hyy hyz hzx hzy hzz"   (rows of h; its COLUMNS are the cell vectors)
      then     "x y z r" per sphere
  Material: FrictViscoMat with Law2_ScGeom_FrictViscoPhys_CundallStrackVisco: a linear normal spring
  kn = 2 E r1 r2 / (r1 + r2) (YADE's Ip2 for FrictMat-like materials), E = 2 KAPPA P0 so that the mean pair
  (r1 = r2 = <r>) has kn / (P0 <d>) = KAPPA; ks = KS_KN kn; a normal dashpot cn = BETAN 2 sqrt(m* kn)
  with BETAN from the restitution EN of an undamped-clip spring-dashpot, e = exp(-pi z / sqrt(1 - z^2));
  Coulomb friction MU (both stages). NOT ViscElMat: in YADE 2023.02a its law adds the periodic image
  velocity with the wrong sign under a velGrad shear (MODE=probe shows it).
  dt = DT_FACTOR * utils.PWaveTimeStep() (PWave = r_min sqrt(rho/E), about half the spring estimate
  sqrt(m_min/kn_min); the GST-like estimate min_i sqrt(m_i/K_i) is reported after the compression).

  Stage 1, isotropic compression: a Python stiffness-scaled controller on the diagonal of O.cell.velGrad,
      L_ii = clip(CTRL_ALPHA (sigma_ii - P0) / (C_iiii T), +-RMAX),  T = CTRL_EVERY dt,
  sigma compression positive (= -utils.getStress()), C the contact tangent stiffness
  (utils.getStressAndTangent), RMAX = COMP_INERTIAL / t_i (t_i = <d> sqrt(rho/P0)); off-diagonal rates 0;
  Cundall damping DAMP_COMP. Ends with cdsim's equilibrium rule: every |sigma_ii - P0| <= STRESS_TOL P0
  and translational fluctuating kinetic energy per grain <= KIN_TOL P0 <d>^3, for HOLD consecutive checks
  CHK_EVERY steps apart; or after MAX_COMP_TIME of simulated time (reported).
  Stage 2, simple shear (for each I of INERTIAL, each from the same compressed state, O.saveTmp/loadTmp):
      velGrad[0,1] = gdot (v_x = gdot y),  gdot = I / (<d> sqrt(rho / P0)),
      LATERAL=stress: sigma_xx, sigma_yy, sigma_zz all held at P0 by the controller (|L_ii| <= 2 gdot);
      LATERAL=fixed:  only sigma_yy held, L_xx = L_zz = 0;
  the controller gets an integral part here (gain SHEAR_ALPHA, integral time CTRL_TI T / SHEAR_ALPHA): the
  shear needs a steady dilation rate, and the proportional controller alone then sits 5 % (I = 1e-3) to 16 %
  (I = 1e-2) below the target (measured, N = 200);
  xz, yz rates 0; no Cundall damping; until F_xy >= GAMMA, F = h h0^-1 (h0 the cell at the shear start: the
  same quantity as cdsim's stage_strain_xy). A sample every DG of strain: the stress (contact part
  -utils.getStress() plus the kinetic part sum m v' v' / V, v' = v - velGrad pos minus the mean, compression
  positive), phi, and every ZEVERY samples the force-bearing contacts (F_n . n > 0): Z = 2 Nc / N and
  Z without rattlers (grains with < RATTLER_MIN force-bearing contacts with non-rattlers, removed
  iteratively: cdsim.post.analyze's rule). Writes OUT_I<I>.json per shear (series + summary) and
  OUT_compression.json. The time spent in the Python callbacks (controller, sampling) is reported too.
  SAVE=1: checkpoints, so that a killed run goes on where it stopped when started again with the same
  parameters: the compressed scene (OUT_compressed.yade.gz, O.save) and, every SAVE_WALL seconds of the
  shear, the scene with the sampler's and the controller's state (OUT_I<I>_shear.yade.gz + .json). A
  resumed shear adds the CPU and wall time of the earlier segments; the time spent saving is booked with
  the sampling time (left out of the per-unit-strain figures). Resuming is not bitwise (O.load rebuilds the
  collider's lists) but it is the same dynamics.

MODE=probe
  Two-sphere probes under a pure velGrad[0,1] shear, no other motion: one pair touching ACROSS the y
  boundary of the periodic cell, one pair inside the cell, both with the branch vector along y. Every grain
  moves with the affine field (huge density: forces do not accelerate them), so the true relative velocity
  at both contacts is the affine gdot * d_y along x. The tangential force grows by ks v_t dt per step: the
  measured v_t / (gdot d_y) must be 1 at both pairs. Done for FrictVisco (used here) and ViscEl (known to be
  wrong across the boundary in YADE 2023.02a), and the sign of the resulting xy stress is checked.
"""

import json
import math
import os
import sys
import time

import numpy as np
from yade import O, utils
from yade.minieigenHP import Matrix3, Vector3
from yade.wrapper import (
    Bo1_Sphere_Aabb,
    ForceResetter,
    FrictViscoMat,
    Ig2_Sphere_Sphere_ScGeom,
    InsertionSortCollider,
    InteractionLoop,
    Ip2_FrictViscoMat_FrictViscoMat_FrictViscoPhys,
    Ip2_ViscElMat_ViscElMat_ViscElPhys,
    Law2_ScGeom_FrictViscoPhys_CundallStrackVisco,
    Law2_ScGeom_ViscElPhys_Basic,
    NewtonIntegrator,
    PyRunner,
    ViscElMat,
)

T_START = time.time()
PARAMS = dict(MODE='run', GAS='', OUT='yade3d', P0='1e4', KAPPA='1e4', KS_KN='0.5', EN='0.1', MU='0.5', RHO='2600',
              INERTIAL='1e-3', GAMMA='1.0', DT_FACTOR='0.4', LATERAL='stress',
              COMP_INERTIAL='5e-3', MAX_COMP_TIME='1.0', CTRL_EVERY='10', CTRL_ALPHA='0.1', SHEAR_ALPHA='0.2',
              CTRL_TI='3', SHEAR_RATE_MAX='2',
              DAMP_COMP='0.4', CHK_EVERY='10', HOLD='5', STRESS_TOL='0.005', KIN_TOL='1e-7',
              DG='0.001', ZEVERY='5', RATTLER_MIN='2', VERLET='0.1', PRINT_EVERY='100', SAVE='0',
              SAVE_WALL='600')


def parse_params():
    p = dict(PARAMS)
    for a in sys.argv[1:]:
        if '=' not in a:
            continue
        k, v = a.split('=', 1)
        k = k.lstrip('-').upper()
        if k not in p:
            raise SystemExit(f'yade_shear3d: unknown parameter {k} (known: {", ".join(sorted(p))})')
        p[k] = v
    return p


P = parse_params()
print('yade_shear3d params', json.dumps(P), flush=True)
P0 = float(P['P0'])
RHO = float(P['RHO'])
KAPPA = float(P['KAPPA'])
KS_KN = float(P['KS_KN'])
EN = float(P['EN'])
MU = float(P['MU'])
CTRL_EVERY = int(P['CTRL_EVERY'])
# damping ratio of a linear spring-dashpot with restitution EN (EN = 0: critical)
BETAN = 1.0 if EN <= 0 else -math.log(EN) / math.sqrt(math.pi ** 2 + math.log(EN) ** 2)

# the controller's state (PyRunner commands are strings run in this script's globals)
ctl = {'on': False, 'rmax': 0.0, 'mask': (1, 1, 1), 'off': Matrix3.Zero, 'target': P0, 'cpu': 0.0,
       'alpha': 0.1, 'ti': 0.0, 'acc': [0.0, 0.0, 0.0]}


def diag_stress_control():
    """Stiffness-scaled PI control of the masked diagonal of velGrad; the off-diagonal part is imposed.

        L_ii = clip(alpha / (C_iiii T) (e_i + A_i / t_I), +-rmax),  e_i = sigma_ii - target,  A_i = sum e_i T,
    T = CTRL_EVERY dt. The proportional part alone relaxes e in T / alpha; it leaves an offset
    e = L_needed C T / alpha when the packing needs a steady rate (dilatancy under shear: 5-15 % of P0 here),
    which the integral part (t_I = CTRL_TI T / alpha, 0: off) removes. The integral stops while the rate is
    clipped (anti-windup)."""
    if not ctl['on']:
        return
    t = time.time()
    s, C = utils.getStressAndTangent()
    T = CTRL_EVERY * O.dt
    L = Matrix3(ctl['off'])
    for i in range(3):
        if ctl['mask'][i]:
            err = -s[i, i] - ctl['target']          # > 0: over-compressed -> expand (L_ii > 0)
            k = C[i, i]
            if k <= 0:
                L[i, i] = math.copysign(ctl['rmax'], err)
                continue
            acc = ctl['acc'][i] + err * T if ctl['ti'] > 0 else 0.0
            rate = ctl['alpha'] * (err + (acc / ctl['ti'] if ctl['ti'] > 0 else 0.0)) / (k * T)
            if abs(rate) < ctl['rmax']:
                ctl['acc'][i] = acc
            L[i, i] = max(-ctl['rmax'], min(ctl['rmax'], rate))
    O.cell.velGrad = L
    ctl['cpu'] += time.time() - t


def engines(ip2, law2, damping):
    return [
        ForceResetter(),
        InsertionSortCollider([Bo1_Sphere_Aabb()], verletDist=VERLET, allowBiggerThanPeriod=True),
        InteractionLoop([Ig2_Sphere_Sphere_ScGeom()], [ip2], [law2]),
        PyRunner(command='diag_stress_control()', iterPeriod=CTRL_EVERY, label='ctrlpy'),
        NewtonIntegrator(damping=damping, label='newton'),
    ]


# ------------------------------------------------------------------------------------------------ probe
def probe_one(law):
    """Two sphere pairs (across the y boundary / inside) under velGrad[0,1] = gdot; measured tangential
    relative velocity over the affine one (1 is right)."""
    O.reset()
    O.periodic = True
    L = 0.02
    O.cell.setBox(L, L, L)
    r = 1e-3
    gdot = 1.0
    young = 2e8
    if law == 'fv':
        mat = O.materials.append(FrictViscoMat(young=young, poisson=0.5, frictionAngle=math.atan(1e3), betan=0.0,
                                               density=1e12))
        ip2, law2 = Ip2_FrictViscoMat_FrictViscoMat_FrictViscoPhys(), Law2_ScGeom_FrictViscoPhys_CundallStrackVisco()
    else:
        mat = O.materials.append(ViscElMat(young=young, poisson=0.5, frictionAngle=math.atan(1e3), en=1.0, et=1.0,
                                           density=1e12))
        ip2, law2 = Ip2_ViscElMat_ViscElMat_ViscElPhys(), Law2_ScGeom_ViscElPhys_Basic()
    gap = 2 * r - 1e-6                      # centre distance: overlap 1 um (YADE's (r1+r2)/(r1+r2-overlap) ~ 1)
    pos = [(0.005, 0.0005, 0.005), (0.005, 0.0005 - gap + L, 0.005),   # across y = 0 (through the image)
           (0.015, 0.009, 0.015), (0.015, 0.009 + gap, 0.015)]        # inside
    for c in pos:
        O.bodies.append(utils.sphere(Vector3(*c), r, material=mat))
    global VERLET
    VERLET = 0.1 * r
    O.engines = engines(ip2, law2, 0.0)
    ctl.update(on=False)
    O.dt = 1e-7
    O.cell.velGrad = Matrix3(0, gdot, 0, 0, 0, 0, 0, 0, 0)
    O.run(20, True)     # NewtonIntegrator gives every grain the affine velocity (and spin -gdot/2) at step 1
    fluct = max((b.state.vel - O.cell.velGrad * b.state.pos).norm() for b in O.bodies)

    def shear_forces():
        out = {}
        for i in O.interactions:
            if i.isReal:
                out[(min(i.id1, i.id2), max(i.id1, i.id2))] = (Vector3(i.phys.shearForce), i.phys.ks, i)
        return out

    def expected_vt(i):
        """Tangential relative velocity at the contact point from the grains' states, with the image of
        grain 2 moving at v2 + velGrad h cellDist (the right image velocity)."""
        s1, s2 = O.bodies[i.id1].state, O.bodies[i.id2].state
        n = i.geom.normal
        cd = Vector3(*[float(k) for k in i.cellDist])
        v2 = s2.vel + O.cell.velGrad * (O.cell.hSize * cd)
        v = v2 - s1.vel + s2.angVel.cross(-r * n) - s1.angVel.cross(r * n)
        return (v - n.dot(v) * n).norm()

    a = shear_forces()
    n = 200
    O.run(n, True)
    b = shear_forces()
    res = {}
    for key, name in (((0, 1), 'across_boundary'), ((2, 3), 'inside')):
        if key not in a or key not in b:
            res[name] = {'error': f'no interaction {key} (found {sorted(b)})'}
            continue
        dF = (b[key][0] - a[key][0]).norm()
        vt = dF / (b[key][1] * n * O.dt)
        ve = expected_vt(b[key][2])
        res[name] = {'v_t_measured': vt, 'v_t_expected': ve, 'ratio': vt / ve, 'cellDist': list(b[key][2].cellDist),
                     'affine_part_gdot_l': gdot * gap, 'spin_z': O.bodies[key[0]].state.angVel[2]}
    s = utils.getStress()                   # YADE: tension positive
    res['max_fluctuating_speed'] = fluct
    res['stress_xy_yade'] = s[0, 1]
    res['tau'] = s[0, 1]                    # tau = -sigma_xy with sigma compression positive (= -getStress())
    res['tau_sign_ok'] = res['tau'] > 0     # the pairs resist the positive shear
    return res


def probe():
    out = {}
    for law in ('fv', 'viscel'):
        out[law] = probe_one(law)
        print('PROBE', law, json.dumps(out[law]), flush=True)
    fv = out['fv']
    # 1 % allowance: YADE scales the translational part by (r1+r2)/(r1+r2-overlap) (anti-ratcheting), +0.1 % here
    ok = all(abs(fv[k].get('ratio', 0.0) - 1.0) < 1e-2 for k in ('across_boundary', 'inside')) and fv['tau_sign_ok']
    ok = ok and abs(fv['across_boundary']['ratio'] / fv['inside']['ratio'] - 1.0) < 1e-6
    out['fv_ok'] = bool(ok)
    vb = out['viscel'].get('across_boundary', {}).get('ratio', float('nan'))
    out['viscel_boundary_bug_seen'] = bool(abs(vb - 1.0) > 1e-2)
    out['note'] = ('ratio = tangential relative velocity seen by the law (shear-force growth / ks) over the one '
                   'from the grain states with the right image velocity; 1 is right. '
                   'FrictVisco must give 1 at both pairs; ViscEl (YADE 2023.02a) is expected to fail across '
                   'the boundary.')
    print('PROBE_RESULT ' + json.dumps(out), flush=True)
    with open(P['OUT'], 'w') as f:
        json.dump(out, f, indent=1)


# ------------------------------------------------------------------------------------------------ run
def read_gas(path):
    with open(path) as f:
        lines = [ln for ln in f if ln.strip() and not ln.startswith('#')]
    head = lines[0].split()
    if head[0] != 'h' or len(head) != 10:
        raise SystemExit(f'yade_shear3d: {path}: line 2 must be "h" and the 9 entries of h by rows')
    h = [float(v) for v in head[1:]]
    rows = np.array([[float(v) for v in ln.split()] for ln in lines[1:]])
    return np.array(h).reshape(3, 3), rows[:, :3], rows[:, 3]


def hsize():
    return np.array([[O.cell.hSize[i, j] for j in range(3)] for i in range(3)])


class Sample:
    """The packing set up from the gas file, and the measures on it."""

    def __init__(self, gas):
        global VERLET
        H, X, R = read_gas(gas)
        self.n = N = len(R)
        r_mean = float(R.mean())
        self.d_mean = d_mean = 2.0 * r_mean
        self.t_i = d_mean * math.sqrt(RHO / P0)
        VERLET = float(P['VERLET']) * r_mean
        self.young = young = 2.0 * KAPPA * P0          # kn = E <r> for the mean pair -> kn / (P0 <d>) = KAPPA
        self.vol_s = float(np.sum(4.0 / 3.0 * math.pi * R ** 3))
        O.periodic = True
        O.cell.hSize = Matrix3(*H.ravel().tolist())
        mat = O.materials.append(FrictViscoMat(young=young, poisson=KS_KN, frictionAngle=math.atan(MU), betan=BETAN,
                                               density=RHO, label='grain'))
        for x, r in zip(X, R, strict=True):
            O.bodies.append(utils.sphere(Vector3(*x.tolist()), float(r), material=mat))
        self.ip2 = Ip2_FrictViscoMat_FrictViscoMat_FrictViscoPhys()
        self.law2 = Law2_ScGeom_FrictViscoPhys_CundallStrackVisco()
        O.engines = engines(self.ip2, self.law2, float(P['DAMP_COMP']))
        self.dt_pwave = utils.PWaveTimeStep()
        O.dt = float(P['DT_FACTOR']) * self.dt_pwave
        m_min = RHO * 4.0 / 3.0 * math.pi * float(R.min()) ** 3
        self.dt_spring = math.sqrt(m_min / (young * float(R.min())))
        print(f'N={N} <d>={d_mean:.5g} m t_i={self.t_i:.4g} s E={young:.4g} Pa kn(<r>)={young * r_mean:.4g} N/m '
              f'betan={BETAN:.4f} PWave={self.dt_pwave:.4g} s sqrt(m_min/kn_min)={self.dt_spring:.4g} s '
              f'dt={O.dt:.4g} s phi0={self.phi():.4f}', flush=True)

    def phi(self):
        return self.vol_s / O.cell.volume

    def fluct_vel(self):
        Lg = O.cell.velGrad
        v = np.array([tuple(b.state.vel - Lg * b.state.pos) for b in O.bodies])
        m = np.array([b.state.mass for b in O.bodies])
        v -= (m[:, None] * v).sum(0) / m.sum()
        return v, m

    def kinetic_per_grain(self):
        v, m = self.fluct_vel()
        return 0.5 * float(np.sum(m[:, None] * v * v)) / self.n

    def stress(self):
        """3x3 stress, compression positive: contact part -getStress() + kinetic part sum m v'v' / V."""
        s = utils.getStress()
        sc = -np.array([[s[i, j] for j in range(3)] for i in range(3)])
        v, m = self.fluct_vel()
        sk = np.einsum('i,ij,ik->jk', m, v, v) / O.cell.volume
        return sc + sk, sk

    def coordination(self):
        """Z = 2 Nc / N over the force-bearing contacts (F_n . n > 0), and without rattlers."""
        N = self.n
        ii, jj = [], []
        nreal = 0
        for c in O.interactions:
            if not c.isReal:
                continue
            nreal += 1
            if c.phys.normalForce.dot(c.geom.normal) > 0:
                ii.append(c.id1)
                jj.append(c.id2)
        i, j = np.array(ii, dtype=np.int64), np.array(jj, dtype=np.int64)
        rat = np.zeros(N, dtype=bool)
        while True:
            alive = ~rat[i] & ~rat[j]
            z = np.bincount(i[alive], minlength=N) + np.bincount(j[alive], minlength=N)
            new = (~rat) & (z < int(P['RATTLER_MIN']))
            if not new.any():
                break
            rat |= new
        nc_nr = int(np.count_nonzero(~rat[i] & ~rat[j]))
        nr = int(rat.sum())
        return dict(Z=2.0 * len(i) / N, Z_nr=2.0 * nc_nr / (N - nr) if N > nr else float('nan'),
                    rattler_fraction=nr / N, Z_real=2.0 * nreal / N)

    def kn_level(self):
        k = [c.phys.kn for c in O.interactions if c.isReal]
        return float(np.mean(k)) / (P0 * self.d_mean) if k else float('nan')

    def crit_dt(self):
        """GlobalStiffnessTimeStepper-like min_i sqrt(m_i / K_i), translations only."""
        K = np.zeros((self.n, 3))
        for c in O.interactions:
            if not c.isReal:
                continue
            n = np.array(tuple(c.geom.normal))
            kk = c.phys.kn * n ** 2 + c.phys.ks * (1 - n ** 2)
            K[c.id1] += kk
            K[c.id2] += kk
        m = np.array([b.state.mass for b in O.bodies])
        t = np.full(K.shape, np.inf)
        np.divide(m[:, None], K, out=t, where=K > 0)
        return float(np.sqrt(t.min()))


# state of the running stage's PyRunner callback (compression_check / sample, run in this script's globals)
stage = {}


def compression_check():
    sm = stage['sample']
    s = utils.getStress()
    okp = all(abs(-s[k, k] - P0) <= stage['tol'] * P0 for k in range(3))
    ke = sm.kinetic_per_grain() if okp else None
    stage['ok'] = stage['ok'] + 1 if (okp and ke <= stage['ke_lim']) else 0
    it = O.iter - stage['it0']
    if it % 20000 == 0:
        kes = '-' if ke is None else f'{ke / stage["ke_lim"]:.3g}'
        print(f'  compression it={it} s/P0=({-s[0, 0] / P0:.4f} {-s[1, 1] / P0:.4f} {-s[2, 2] / P0:.4f}) '
              f'phi={sm.phi():.4f} KE/lim={kes} wall={time.time() - stage["t0"]:.1f}', flush=True)
    if stage['ok'] >= int(P['HOLD']):
        stage['done'] = True
        O.pause()
    elif it >= stage['max_steps']:
        O.pause()


def compress(sm):
    stage.clear()
    stage.update(sample=sm, ok=0, done=False, it0=O.iter, max_steps=int(float(P['MAX_COMP_TIME']) / O.dt),
                 tol=float(P['STRESS_TOL']), ke_lim=float(P['KIN_TOL']) * P0 * sm.d_mean ** 3, t0=time.time())
    ctl.update(on=True, rmax=float(P['COMP_INERTIAL']) / sm.t_i, mask=(1, 1, 1), off=Matrix3.Zero, cpu=0.0,
               alpha=float(P['CTRL_ALPHA']), ti=0.0)
    O.engines = O.engines + [PyRunner(command='compression_check()', iterPeriod=int(P['CHK_EVERY']), label='chk')]
    O.run()
    O.wait()
    t_comp = time.time() - stage['t0']
    O.engines = O.engines[:-1]
    steps = O.iter - stage['it0']
    s, _ = sm.stress()
    zc = sm.coordination()
    dtc = sm.crit_dt()
    comp = dict(equilibrium=stage['done'], steps=steps, sim_time_s=steps * O.dt, wall_s=t_comp, phi=sm.phi(),
                stress_over_P0=(np.diag(s) / P0).tolist(), **zc, kn_over_p_d=sm.kn_level(), dt=O.dt,
                dt_pwave=sm.dt_pwave, dt_spring_min_pair=sm.dt_spring, dt_crit_gst=dtc, dt_over_crit_gst=O.dt / dtc,
                h=hsize().tolist())
    print(f'STAGE compression: equilibrium={stage["done"]} steps={steps} ({steps * O.dt:.4g} s simulated) '
          f'wall={t_comp:.1f} s phi={comp["phi"]:.4f} Z={zc["Z"]:.3f} Z_nr={zc["Z_nr"]:.3f} '
          f'kn/(p<d>)={comp["kn_over_p_d"]:.4g} dt/dt_crit(GST)={comp["dt_over_crit_gst"]:.3f}', flush=True)
    with open(P['OUT'] + '_compression.json', 'w') as f:
        json.dump(dict(compression=comp, params=P, N=sm.n, d_mean=sm.d_mean, t_i=sm.t_i, young=sm.young,
                       betan=BETAN), f, indent=1)
    return comp


def gamma_now():
    return float((hsize() @ stage['h0inv'])[0, 1])


def sample():
    sm = stage['sample']
    g = gamma_now()
    if g >= stage['next'] - 1e-12 or g >= stage['gamma_end']:
        ts = time.time()
        s, sk = sm.stress()
        L = O.cell.velGrad
        row = dict(gamma=g, sxx=s[0, 0], syy=s[1, 1], szz=s[2, 2], sxy=s[0, 1], sxz=s[0, 2], syz=s[1, 2],
                   kin_yy=sk[1, 1], phi=sm.phi(), wall=ts - stage['t0'], step=O.iter - stage['it0'],
                   Lxx=L[0, 0], Lyy=L[1, 1], Lzz=L[2, 2])
        if stage['k'] % int(P['ZEVERY']) == 0:
            row.update(sm.coordination())
        stage['series'].append(row)
        if stage['k'] % int(P['PRINT_EVERY']) == 0:
            print(f'  I={stage["I"]:g} shear gamma={g:.3f} s/P0=({s[0, 0] / P0:.3f} {s[1, 1] / P0:.3f} '
                  f'{s[2, 2] / P0:.3f}) mu*={-s[0, 1] / s[1, 1]:.3f} phi={row["phi"]:.4f} '
                  f'wall={ts - stage["t0"]:.1f}', flush=True)
        stage['k'] += 1
        stage['next'] += float(P['DG'])
        stage['cpu'] += time.time() - ts
        if stage['save'] and time.time() - stage['last_save'] > float(P['SAVE_WALL']) and g < stage['gamma_end']:
            save_shear()
    if g >= stage['gamma_end']:
        O.pause()


def shear_files(I):
    return f'{P["OUT"]}_I{I:g}_shear.yade.gz', f'{P["OUT"]}_I{I:g}_shear.json'


def save_shear():
    """Checkpoint of a running shear: the scene (O.save) and this script's state (stage, ctl), written to
    temporary names and renamed, so that a kill during the save leaves the previous checkpoint."""
    ts = time.time()
    scene, state = shear_files(stage['I'])
    O.save(scene + '.tmp.yade.gz')
    keep = {k: v for k, v in stage.items() if k not in ('sample', 'h0inv', 'c0', 't0')}
    keep.update(h0inv=stage['h0inv'].tolist(), cpu_done=stage['cpu_prev'] + time.process_time() - stage['c0'],
                wall_done=ts - stage['t0'], iter=O.iter)
    c = dict(ctl)
    c['off'] = [[ctl['off'][i, j] for j in range(3)] for i in range(3)]
    c['mask'] = list(ctl['mask'])
    with open(state + '.tmp', 'w') as f:
        json.dump(dict(stage=keep, ctl=c), f)
    os.replace(scene + '.tmp.yade.gz', scene)
    os.replace(state + '.tmp', state)
    stage['last_save'] = time.time()
    stage['cpu'] += stage['last_save'] - ts
    print(f'  checkpoint at gamma={gamma_now():.4f} ({stage["last_save"] - ts:.1f} s)', flush=True)


def resume_shear(sm, I):
    """The shear's checkpoint, loaded (True), or False when there is none."""
    scene, state = shear_files(I)
    if not (P['SAVE'] == '1' and os.path.exists(scene) and os.path.exists(state)):
        return False
    with open(state) as f:
        d = json.load(f)
    O.load(scene)
    st, c = d['stage'], d['ctl']
    stage.clear()
    stage.update(st)
    stage.update(sample=sm, h0inv=np.array(st['h0inv']), cpu_prev=st['cpu_done'], wall_prev=st['wall_done'])
    c['off'] = Matrix3(*[v for row in c['off'] for v in row])
    c['mask'] = tuple(c['mask'])
    ctl.update(c)
    print(f'  resumed the I={I:g} shear at gamma={gamma_now():.4f} (step {O.iter - stage["it0"]}, '
          f'{stage["cpu_prev"]:.0f} s of CPU before)', flush=True)
    return True


def shear(sm, I, comp):
    if P['SAVE'] == '1' and os.path.exists(f'{P["OUT"]}_I{I:g}.json'):
        print(f'shear I={I:g}: finished before ({P["OUT"]}_I{I:g}.json), not rerun', flush=True)
        return
    if resume_shear(sm, I):
        gdot = I / sm.t_i
        lateral = P['LATERAL']
        mask = ctl['mask']
    else:
        gdot, lateral, mask = start_shear(sm, I)
    stage.update(save=P['SAVE'] == '1', last_save=time.time())
    stage['t0'] = time.time() - stage['wall_prev']
    stage['c0'] = time.process_time()
    O.run()
    O.wait()
    t_shear = time.time() - stage['t0']
    c_shear = stage['cpu_prev'] + time.process_time() - stage['c0']
    shear_finish(sm, I, comp, gdot, lateral, t_shear, c_shear)


def start_shear(sm, I):
    """The shear stage set up from the compressed state: (gdot, lateral, mask)."""
    O.loadTmp('compressed')
    # keep the loaded engines: the NewtonIntegrator keeps its prevVelGrad, so only the CHANGE of velGrad
    # below kicks the grains (a fresh integrator would add the whole velGrad field once more)
    O.engines[-1].damping = 0.0
    gdot = I / sm.t_i
    lateral = P['LATERAL']
    if lateral not in ('stress', 'fixed'):
        raise SystemExit('LATERAL must be stress or fixed')
    mask = (1, 1, 1) if lateral == 'stress' else (0, 1, 0)
    off = Matrix3(0, gdot, 0, 0, 0, 0, 0, 0, 0)
    alpha = float(P['SHEAR_ALPHA'])
    ctl.update(on=True, rmax=float(P['SHEAR_RATE_MAX']) * gdot, mask=mask, off=off, cpu=0.0, alpha=alpha,
               ti=float(P['CTRL_TI']) * CTRL_EVERY * O.dt / alpha, acc=[0.0] * 3)
    L0 = Matrix3(off)
    for k in range(3):
        if mask[k]:
            L0[k, k] = max(-ctl['rmax'], min(ctl['rmax'], O.cell.velGrad[k, k]))
    O.cell.velGrad = L0
    dg = float(P['DG'])
    stage.clear()
    stage.update(sample=sm, I=I, h0inv=np.linalg.inv(hsize()), series=[], k=0, next=0.0, cpu=0.0,
                 gamma_end=float(P['GAMMA']), it0=O.iter)
    every = max(10, int(0.1 * dg / (gdot * O.dt)))    # look 10 times per sample interval
    O.engines = O.engines + [PyRunner(command='sample()', iterPeriod=every, label='sampler')]
    # CPU time of this process (robust to other jobs on the machine), and of earlier segments when resumed
    stage.update(cpu_prev=0.0, wall_prev=0.0)
    return gdot, lateral, mask


def shear_finish(sm, I, comp, gdot, lateral, t_shear, c_shear):
    steps = O.iter - stage['it0']
    g_end = gamma_now()
    summ = dict(code='yade', N=sm.n, inertial=I, gdot=gdot, lateral=lateral, gamma_end=g_end, steps=steps,
                wall_shear_s=t_shear, wall_per_unit_strain_s=t_shear / g_end,
                python_control_s=ctl['cpu'], python_sampling_s=stage['cpu'],
                wall_per_unit_strain_no_sampling_s=(t_shear - stage['cpu']) / g_end,
                cpu_shear_s=c_shear, cpu_per_unit_strain_no_sampling_s=(c_shear - stage['cpu']) / g_end,
                us_per_step_particle=1e6 * t_shear / max(1, steps) / sm.n, dt=O.dt, dt_pwave=sm.dt_pwave,
                kn_over_p_d=sm.kn_level(), young=sm.young, betan=BETAN, en=EN, ks_kn=KS_KN, mu=MU, kappa=KAPPA,
                P0=P0, rho=RHO, d_mean=sm.d_mean, t_i=sm.t_i, compression=comp,
                threads=os.environ.get('OMP_NUM_THREADS'))
    print(f'STAGE shear I={I:g}: steps={steps} wall={t_shear:.1f} s ({summ["us_per_step_particle"]:.3g} '
          f'us/step/particle; sampling {stage["cpu"]:.1f} s, controller {ctl["cpu"]:.1f} s) gamma={g_end:.4f}',
          flush=True)
    out = f'{P["OUT"]}_I{I:g}.json'
    with open(out, 'w') as f:
        json.dump(dict(summary=summ, series=stage['series'], params=P), f)
    print('WROTE', out, flush=True)
    for f in shear_files(I):
        if os.path.exists(f):
            os.remove(f)


def run():
    sm = Sample(P['GAS'])
    scene, state = P['OUT'] + '_compressed.yade.gz', P['OUT'] + '_compression.json'
    if P['SAVE'] == '1' and os.path.exists(scene) and os.path.exists(state):
        O.load(scene)
        with open(state) as f:
            comp = json.load(f)['compression']
        print(f'compressed state loaded from {scene} (phi={sm.phi():.4f})', flush=True)
    else:
        comp = compress(sm)
        if P['SAVE'] == '1':
            O.save(scene + '.tmp.yade.gz')
            os.replace(scene + '.tmp.yade.gz', scene)
    O.saveTmp('compressed')
    for I in [float(v) for v in P['INERTIAL'].split(',') if v.strip()]:
        shear(sm, I, comp)
    print(f'total wall {time.time() - T_START:.1f} s', flush=True)


VERLET = 0.0
if P['MODE'] == 'probe':
    probe()
elif P['MODE'] == 'run':
    if not P['GAS']:
        raise SystemExit('yade_shear3d: GAS=file is required (written by scripts/yade_compare.py)')
    run()
else:
    raise SystemExit('MODE must be run or probe')
