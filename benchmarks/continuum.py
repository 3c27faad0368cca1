"""An independent axisymmetric reference for the single-particle landscapes (issue 19, item 4).

The same model as the package (SPEC section 1, paper eqs. 1-3 and 14-16, Table 1), solved
without triangles and without any of the package's code: numpy and scipy only.

Model (units R_v = 1). The membrane is a closed surface of revolution about the z axis, given
by its generating curve (r(s), z(s)), s the arclength from the north pole (s = 0) to the south
pole (s = L), and the tangent angle psi(s):

    dr/ds = cos psi,  dz/ds = -sin psi,  psi(0) = 0,  psi(L) = pi,  r(0) = r(L) = 0.

Principal curvatures c1 = psi', c2 = sin(psi)/r (a sphere: psi = s/R, H = +1/R), dA = 2 pi r ds.

    E_b  = int 2 kb H^2 dA = pi kb int (psi' + sin psi / r)^2 r ds          (H0 = 0, no Gaussian term)
    E_a  = ka (A - A0)^2 / A0,   A = 2 pi int r ds                           (kv = 0: no volume term)
    E_ad = 2 pi int U (exp(-2d/rho) - 2 exp(-d/rho)) r ds,  d = |x - c_p| - R_p
    chi  = -E_ad / (4 pi U R_p^2),  U = u kb / R_p^2

The particle (centre c_p = origin) sits on the axis; the membrane's north pole height z0 is an
unknown, so the particle's position relative to the vesicle is optimised. "outside": the
particle is outside the vesicle and the membrane wraps it by invaginating (psi runs negative
along the contact: H = -1/R_p there); "inside": the particle is inside and pushes a bud out
(psi runs positive along the contact, H = +1/R_p). Both sides use the same functional; only the
start differs (the two are different branches of constrained minima).

Discretisation. psi at N+1 nodes s_i = L t_i (t_i fixed fractions of the total length, graded
around the contact line); the curve is the polygon whose segment i has length h_i = L (t_{i+1} - t_i)
and direction m_i = (psi_i + psi_{i+1})/2 (midpoint rule for r and z). Each segment contributes
its midpoint value: c1_i = (psi_{i+1} - psi_i)/h_i, c2_i = sin(m_i)/rbar_i, rbar_i, zbar_i the
segment midpoint. Second order in h (measured: docs/continuum.md). Unknowns: psi_1..psi_{N-1}, L, z0.
The closure r(L) = 0 is an equality constraint; so that r stays positive at both poles while it
is not yet met, r_i = R_i - t_i R_N with R_i the cumulative sum from the north pole (this only
changes the functions off the constraint surface).

Constraint chi = chi* is exact (an equality with a Lagrange multiplier, no bias term): the
method of multipliers. The augmented Lagrangian E + lam.c + k/2 |c|^2, c = (r(L), chi - chi*),
k = 100, is minimised by Newton's method with Levenberg-Marquardt damping (H + mu diag|H|, mu
set by the ratio of actual to predicted decrease), analytic gradients (hand-written reverse
mode) and the exact Hessian (complex-step differentiation of that gradient, all directions in
one batched pass); then lam += k c, until |c| < 1e-10 and the gradient < 1e-10. At the end the
penalty is zero to round-off, lam is the exact constraint's multiplier and the landscape's
slope is dE_total/dchi* = -lam_chi (printed; checked against finite differences).

Branches: at fixed chi* the constrained minimum need not be unique (R_p = 0.4 outside has two
above chi ~ 0.7: the adhered branch, and "pressed" states whose contact zone sits inside the
soft repulsive side of the Morse well). A landscape solves every window from its own wrapped
start and again by continuation from its neighbours, upwards and downwards in chi*, keeps the
lowest and prints the others.

Grid: node density proportional to 1 + A / (1 + ((s - s_c)/w)^2), s_c the contact line (where
d first exceeds rho from the pole), w = 1.5 sqrt(rho R_p) (the width of the peeling zone), A = 30.
After each solve the contact line is measured and, if it moved by more than w/4, the grid is
rebuilt there and the solve repeated.

Run from the repository root:

    python benchmarks/continuum.py                       # R_p = 0.3 outside, chi* = 0.1..0.9
    python benchmarks/continuum.py --radius 0.2 --side inside --n 400 --targets 0.05:0.95:0.05
    python benchmarks/continuum.py --all                 # R_p = 0.2, 0.3, 0.4, in and out
    python benchmarks/continuum.py --verify              # free sphere, grid doubling, slope, limits
    python benchmarks/continuum.py --sharp               # rho -> 0 at chi* = 0.1 ... 0.9

Nothing here imports jaxvesicle. The results and the method are written up in docs/continuum.md.
"""

from __future__ import annotations

import os

# one BLAS thread: the dense 400 x 400 algebra is ~40x slower with two threads fighting over a
# shared 2-core machine (measured); set before numpy loads (a user's own setting wins)
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import csv
import dataclasses
import math
import sys
import time

import numpy as np
from scipy import linalg, optimize

# Table 1 (R_v = 1)
KB = 0.01
KA = 1.0
A0 = 4.0 * math.pi
U_RED = 2.0
RHO = 0.01
NORM = 8.0 * math.pi * KB

N_DEFAULT = 200       # segments of the generating curve
GRID_PEAK = 30.0      # A: node density at the contact line / far density - 1
GRID_WIDTH = 1.5      # w = GRID_WIDTH * sqrt(rho R_p), the peeling zone's width
TOL_GRAD = 1e-10      # largest gradient component of the augmented Lagrangian at the end
TOL_CONS = 1e-10      # |chi - chi*| and |r(L)| at the end
K_CHI = 100.0         # augmented-Lagrangian penalty on chi - chi* (energy units; the landscape's
                      # own curvature d2E/dchi2 is of order 8 pi kb = 0.25)
K_CLOSE = 100.0       # ... and on the closure r(L)
CSTEP = 1e-30         # complex step
RHOS_SHARP = (0.01, 0.005, 0.0025, 0.00125)


@dataclasses.dataclass(frozen=True)
class Params:
    rp: float = 0.3
    side: str = "outside"
    rho: float = RHO
    u: float = U_RED
    kb: float = KB
    ka: float = KA
    a0: float = A0

    @property
    def U(self) -> float:
        return self.u * self.kb / self.rp ** 2

    @property
    def chi_norm(self) -> float:
        return 4.0 * math.pi * self.U * self.rp ** 2


@dataclasses.dataclass
class Grid:
    t: np.ndarray      # node fractions, N+1, t[0] = 0, t[N] = 1
    tau: np.ndarray    # segment fractions, N
    sc: float          # contact line the grid is graded around (arclength)
    width: float

    @property
    def n(self) -> int:
        return len(self.tau)


def make_grid(n: int, length: float, sc: float | None, width: float, peak: float = GRID_PEAK) -> Grid:
    """Nodes with density 1 + peak / (1 + ((s - sc)/width)^2) on [0, length]; uniform if sc is None."""
    if sc is None or peak == 0.0:
        t = np.linspace(0.0, 1.0, n + 1)
        return Grid(t, np.diff(t), float("nan"), width)
    s = np.linspace(0.0, length, 200001)
    F = s + peak * width * (np.arctan((s - sc) / width) + np.arctan(sc / width))
    target = np.linspace(0.0, F[-1], n + 1)
    t = np.interp(target, F, s) / length
    t[0], t[-1] = 0.0, 1.0
    return Grid(t, np.diff(t), float(sc), width)


# --------------------------------------------------------------------------------------------
# energy, its gradient (hand-written reverse mode), complex-step Hessian

def forward(X, P: Params, G: Grid):
    """X: (B, N+1) rows [psi_1..psi_{N-1}, L, z0]; real or complex (complex step)."""
    N = G.n
    B = X.shape[0]
    psi = np.empty((B, N + 1), dtype=X.dtype)
    psi[:, 0] = 0.0
    psi[:, N] = math.pi
    psi[:, 1:N] = X[:, : N - 1]
    L = X[:, N - 1 : N]
    z0 = X[:, N : N + 1]
    h = L * G.tau
    m = 0.5 * (psi[:, 1:] + psi[:, :-1])
    dpsi = psi[:, 1:] - psi[:, :-1]
    cm, sm = np.cos(m), np.sin(m)
    dr = h * cm
    dz = -h * sm
    R = np.zeros((B, N + 1), dtype=X.dtype)
    R[:, 1:] = np.cumsum(dr, axis=1)
    g = R[:, -1:]
    r = R - G.t * g
    Z = np.empty((B, N + 1), dtype=X.dtype)
    Z[:, :1] = z0
    Z[:, 1:] = z0 + np.cumsum(dz, axis=1)
    rb = 0.5 * (r[:, 1:] + r[:, :-1])
    zb = 0.5 * (Z[:, 1:] + Z[:, :-1])
    c1 = dpsi / h
    c2 = sm / rb
    Hs = c1 + c2
    Eb = math.pi * P.kb * np.sum(h * Hs * Hs * rb, axis=1)
    A = 2.0 * math.pi * np.sum(h * rb, axis=1)
    Ea = P.ka * (A - P.a0) ** 2 / P.a0
    D = np.sqrt(rb * rb + zb * zb)
    e = np.exp(-(D - P.rp) / P.rho)
    V = P.U * (e * e - 2.0 * e)
    dV = P.U * (-2.0 * e * e + 2.0 * e) / P.rho
    Ead = 2.0 * math.pi * np.sum(h * rb * V, axis=1)
    return dict(psi=psi, L=L, z0=z0, h=h, m=m, cm=cm, sm=sm, r=r, Z=Z, rb=rb, zb=zb, c1=c1,
                c2=c2, Hs=Hs, Eb=Eb, A=A, Ea=Ea, D=D, V=V, dV=dV, Ead=Ead, g=g[:, 0])


def _backward(c, P: Params, G: Grid, wb, wa, wad, wg):
    """Gradient of wb E_b + wa E_a + wad E_ad + wg r_N with respect to X (weights scalars or (B, 1))."""
    N = G.n
    h, rb, zb, Hs, c1, c2 = c["h"], c["rb"], c["zb"], c["Hs"], c["c1"], c["c2"]
    V, dV, D, cm, sm = c["V"], c["dV"], c["D"], c["cm"], c["sm"]
    two_pi = 2.0 * math.pi
    Aadj = 2.0 * P.ka * (c["A"][:, None] - P.a0) / P.a0
    rb_adj = (wb * math.pi * P.kb * h * (Hs * Hs - 2.0 * Hs * c2) + wa * Aadj * two_pi * h
              + wad * two_pi * h * (V + rb * dV * rb / D))
    zb_adj = wad * two_pi * h * rb * dV * zb / D
    sm_adj = wb * two_pi * P.kb * h * Hs
    c1_adj = wb * two_pi * P.kb * h * Hs * rb
    h_adj = (wb * math.pi * P.kb * Hs * Hs * rb + wa * Aadj * two_pi * rb + wad * two_pi * rb * V
             - c1_adj * c1 / h)
    B = h.shape[0]
    rn = np.zeros((B, N + 1), dtype=h.dtype)
    rn[:, :-1] += 0.5 * rb_adj
    rn[:, 1:] += 0.5 * rb_adj
    zn = np.zeros((B, N + 1), dtype=h.dtype)
    zn[:, :-1] += 0.5 * zb_adj
    zn[:, 1:] += 0.5 * zb_adj
    g_adj = wg - np.sum(G.t * rn, axis=1, keepdims=True)
    R_adj = rn
    R_adj[:, -1:] += g_adj
    dr_adj = np.cumsum(R_adj[:, :0:-1], axis=1)[:, ::-1]
    dz_adj = np.cumsum(zn[:, :0:-1], axis=1)[:, ::-1]
    z0_adj = np.sum(zn, axis=1)
    h_adj = h_adj + dr_adj * cm - dz_adj * sm
    m_adj = -dr_adj * h * sm - dz_adj * h * cm + sm_adj * cm
    psi_adj = np.zeros((B, N + 1), dtype=h.dtype)
    psi_adj[:, :-1] += 0.5 * m_adj - c1_adj / h
    psi_adj[:, 1:] += 0.5 * m_adj + c1_adj / h
    L_adj = np.sum(h_adj * G.tau, axis=1)
    return np.concatenate([psi_adj[:, 1:N], L_adj[:, None], z0_adj[:, None]], axis=1)


def evaluate(x, P: Params, G: Grid, grads: bool = False):
    """Energies (E = E_b + E_a + E_ad), chi, r(L) (key "g") at one point x (real, (N+1,)); with
    grads, also the gradients of E, E_ad and r(L) (keys gE, gad, gg)."""
    c = forward(x[None, :], P, G)
    out = {k: float(c[k][0]) for k in ("Eb", "Ea", "Ead", "A", "g")}
    out["E"] = out["Eb"] + out["Ea"] + out["Ead"]
    out["chi"] = -out["Ead"] / P.chi_norm if P.chi_norm > 0 else 0.0
    out["rb_min"] = float(np.min(c["rb"][0]))
    out["cache"] = c
    if grads:
        out["gE"] = _backward(c, P, G, 1.0, 1.0, 1.0, 0.0)[0]
        out["gad"] = _backward(c, P, G, 0.0, 0.0, 1.0, 0.0)[0]
        out["gg"] = _backward(c, P, G, 0.0, 0.0, 0.0, 1.0)[0]
    return out


# --------------------------------------------------------------------------------------------
# a wrapped start: contact arc on the particle, a neck arc, a spherical mother vesicle

def _arc_curve(P: Params, chi: float, rn_frac: float = 0.5):
    """Breakpoints (s, psi) of a generating curve made of three circular arcs - the contact arc
    on the particle (polar angle theta, chi = (1 - cos theta)/2), a neck arc of radius r_n
    tangent to the particle, a mother sphere centred on the axis - with area A0; its north-pole
    height z0 (particle centre at the origin) and the contact line's arclength."""
    a = P.rp
    sgn = -1.0 if P.side == "outside" else 1.0
    theta = math.acos(1.0 - 2.0 * min(max(chi, 1e-4), 0.9999))
    rn = rn_frac * a
    if theta > 0.5 * math.pi:
        # the neck passes psi = -+pi/2, where r = (a + rn) sin(theta) - rn: keep it off the axis
        rn = min(rn, 0.5 * a * math.sin(theta) / (1.0 - math.sin(theta)))
    s1 = a * theta
    psi1 = sgn * theta
    cx = (a + rn) * math.sin(theta)          # the neck arc's centre, radially

    def build(phi):
        s2 = s1 + rn * abs(phi - psi1)       # neck: psi from psi1 to phi, curvature -sgn/rn
        r2 = cx - sgn * rn * math.sin(phi)   # r at the end of the neck
        rm = r2 / math.sin(phi)              # the mother arc ends on the axis
        return [(0.0, 0.0), (s1, psi1), (s2, phi), (s2 + rm * (math.pi - phi), math.pi)], r2, rm

    def area(phi):
        _, r2, rm = build(phi)
        if r2 <= 0.0 or rm <= 0.0:
            return float("inf")
        cap = 2.0 * math.pi * a * a * (1.0 - math.cos(theta))
        neck = 2.0 * math.pi * rn * abs(cx * (phi - psi1) + sgn * rn * (math.cos(phi) - math.cos(psi1)))
        mother = 2.0 * math.pi * rm * rm * (1.0 + math.cos(phi))
        return cap + neck + mother

    f = lambda p: area(p) - P.a0
    phis = np.geomspace(1e-6, 0.5 * math.pi, 200)
    vals = [f(p) for p in phis]
    for lo, hi, flo, fhi in zip(phis[:-1], phis[1:], vals[:-1], vals[1:]):
        if np.isfinite(flo) and np.isfinite(fhi) and flo * fhi <= 0:
            break
    else:
        raise SolveError(f"no wrapped start for chi = {chi}")
    phi = optimize.brentq(f, lo, hi, xtol=1e-14)
    bps, _, _ = build(phi)
    z0 = -a if P.side == "outside" else a   # the pole at the particle's bottom / top
    return bps, z0, s1


def _start_from_arcs(P: Params, chi_geom: float, n: int):
    bps, z0, sc = _arc_curve(P, chi_geom)
    L = bps[-1][0]
    G = make_grid(n, L, sc, grid_width(P))
    psi = np.interp(G.t * L, [b[0] for b in bps], [b[1] for b in bps])
    return np.concatenate([psi[1:-1], [L, z0]]), G


def grid_width(P: Params) -> float:
    return GRID_WIDTH * math.sqrt(P.rho * P.rp)


def start_state(P: Params, chi: float, n: int):
    """The arc start whose chi (Morse tails included) equals chi: its contact angle is found by
    root finding, so that the solver starts on (or next to) the constraint surface."""
    def f(cg):
        x, G = _start_from_arcs(P, cg, n)
        return evaluate(x, P, G)["chi"] - chi
    try:
        lo, hi = 1e-4, 0.9999
        cg = optimize.brentq(f, lo, hi, xtol=1e-6) if f(lo) < 0 < f(hi) else chi
    except (SolveError, ValueError):
        cg = chi
    return _start_from_arcs(P, cg, n)


def regrid(x, G: Grid, n: int, sc: float, width: float):
    """The same curve on a new grid (n segments graded around sc): psi interpolated in s."""
    N = G.n
    L = x[N - 1]
    psi = np.concatenate([[0.0], x[: N - 1], [math.pi]])
    G2 = make_grid(n, L, sc, width)
    psi2 = np.interp(G2.t * L, G.t * L, psi)
    return np.concatenate([psi2[1:-1], x[N - 1:]]), G2


def contact_line(x, P: Params, G: Grid) -> float:
    """Arclength where d first exceeds rho, walking from the north pole (nan: no contact)."""
    c = forward(x[None, :], P, G)
    d = c["D"][0] - P.rp
    s_mid = 0.5 * (G.t[1:] + G.t[:-1]) * x[G.n - 1]
    idx = np.nonzero(d > P.rho)[0]
    if len(idx) == 0 or idx[0] == 0:
        return float("nan")
    i = idx[0]
    return float(np.interp(P.rho, [d[i - 1], d[i]], [s_mid[i - 1], s_mid[i]]))


# --------------------------------------------------------------------------------------------
# the constrained minimum: augmented Lagrangian, Levenberg-Marquardt-damped Newton inside

class SolveError(RuntimeError):
    pass


def _al_weights(c, P: Params, chi_target, lam_g, lam_chi, closure):
    """Per-row weights (wad, wg) of the augmented Lagrangian's gradient, from a forward cache."""
    wad, wg = 1.0, 0.0
    if chi_target is not None:
        cchi = -c["Ead"][:, None] / P.chi_norm - chi_target
        wad = 1.0 - (lam_chi + K_CHI * cchi) / P.chi_norm
    if closure:
        wg = lam_g + K_CLOSE * c["g"][:, None]
    return wad, wg


def _al_value(ev, chi_target, lam_g, lam_chi, closure):
    f = ev["E"]
    if chi_target is not None:
        cc = ev["chi"] - chi_target
        f += lam_chi * cc + 0.5 * K_CHI * cc * cc
    if closure:
        f += lam_g * ev["g"] + 0.5 * K_CLOSE * ev["g"] ** 2
    return f


def al_gradient(x, P: Params, G: Grid, chi_target, lam_g=0.0, lam_chi=0.0, closure=True):
    c = forward(x[None, :], P, G)
    wad, wg = _al_weights(c, P, chi_target, lam_g, lam_chi, closure)
    return _backward(c, P, G, 1.0, 1.0, wad, wg)[0]


def al_hessian(x, P: Params, G: Grid, chi_target, lam_g=0.0, lam_chi=0.0, closure=True, free=None):
    """Exact Hessian (free x free) of the augmented Lagrangian: complex step on its gradient,
    all directions in one batched pass."""
    free = np.arange(len(x)) if free is None else np.asarray(free)
    k = len(free)
    X = np.tile(x.astype(complex), (k, 1))
    X[np.arange(k), free] += 1j * CSTEP
    c = forward(X, P, G)
    wad, wg = _al_weights(c, P, chi_target, lam_g, lam_chi, closure)
    H = _backward(c, P, G, 1.0, 1.0, wad, wg).imag[:, free] / CSTEP
    return 0.5 * (H + H.T)


def solve_constrained(x, P: Params, G: Grid, chi_target: float | None, free=None, closure=True,
                      maxit: int = 400, verbose: bool = False):
    """Minimise E_b + E_a + E_ad subject to r(L) = 0 and (if chi_target) chi = chi_target.

    Method of multipliers: the augmented Lagrangian E + lam c + k/2 c^2 (c = (r(L), chi - chi*))
    is minimised without constraints by Newton's method with the exact Hessian and
    Levenberg-Marquardt damping (H + mu diag|H|, mu adapted by the ratio of the actual to the
    predicted decrease; any step that puts r <= 0 is refused); then lam += k c, until
    |c| < TOL_CONS and the gradient < TOL_GRAD. At the end c = 0 to round-off, so the
    penalty adds nothing and lam is the exact constraint's Lagrange multiplier.
    Returns x, lam = [lam_closure, lam_chi] (those in use), the evaluation at x, a summary."""
    x = x.astype(float).copy()
    free = np.arange(len(x)) if free is None else np.asarray(free)
    lam_g, lam_chi = 0.0, 0.0
    mu = 1e-3
    it = 0
    best_c = float("inf")
    stalls = 0

    def ev_ok(xx):
        e = evaluate(xx, P, G)
        return e, bool(e["rb_min"] > 0 and np.isfinite(e["E"]))

    def residual(e):
        rc = abs(e["chi"] - chi_target) if chi_target is not None else 0.0
        return max(rc, abs(e["g"]) if closure else 0.0)

    ev, good = ev_ok(x)
    if not good:
        raise SolveError("the start state is not valid (r <= 0)")
    for outer in range(80):
        while True:                                        # inner: Newton on the AL function
            grad = al_gradient(x, P, G, chi_target, lam_g, lam_chi, closure)[free]
            gnorm = float(np.max(np.abs(grad)))
            res_c = residual(ev)
            if verbose:
                print(f"  it {it:3d} outer {outer} E {ev['E']:.12f} chi {ev['chi']:.8f} "
                      f"|grad| {gnorm:.2e} |c| {res_c:.2e} mu {mu:.1e}")
            if gnorm < max(TOL_GRAD, min(1e-4, 1e-2 * res_c)):
                break
            it += 1
            if it > maxit:
                raise SolveError(f"no convergence in {maxit} Newton steps "
                                 f"(|grad| {gnorm:.2e}, |c| {res_c:.2e})")
            H = al_hessian(x, P, G, chi_target, lam_g, lam_chi, closure, free)
            D = np.diag(np.maximum(np.abs(np.diag(H)), 1e-10 * np.max(np.abs(np.diag(H)))))
            f0 = _al_value(ev, chi_target, lam_g, lam_chi, closure)
            accepted = False
            for _ in range(80):
                try:
                    cf = linalg.cho_factor(H + mu * D)
                except linalg.LinAlgError:
                    mu = max(4.0 * mu, 1e-8)
                    continue
                p = -linalg.cho_solve(cf, grad)
                pred = -(grad @ p + 0.5 * p @ H @ p)
                xt = x.copy()
                xt[free] += p
                evt, good = ev_ok(xt)
                if good:
                    if pred < 1e-15 * max(1.0, abs(f0)):
                        ratio, accepted = 1.0, True   # below round-off: f cannot judge a Newton step
                    else:
                        ratio = (f0 - _al_value(evt, chi_target, lam_g, lam_chi, closure)) / pred
                        accepted = ratio > 1e-2
                if accepted:
                    break
                mu = max(4.0 * mu, 1e-8)
            if not accepted:
                raise SolveError(f"no acceptable step at Newton step {it} (|grad| {gnorm:.2e})")
            mu = mu / 4.0 if ratio > 0.75 else (2.0 * mu if ratio < 0.25 else mu)
            mu = 0.0 if mu < 1e-12 else mu
            x, ev = xt, evt
        # outer: converged, or update the multipliers
        res_c = residual(ev)
        cchi = ev["chi"] - chi_target if chi_target is not None else 0.0
        lam = np.array(([lam_g + K_CLOSE * ev["g"]] if closure else [])
                       + ([lam_chi + K_CHI * cchi] if chi_target is not None else []))
        if res_c < TOL_CONS and gnorm < 10.0 * TOL_GRAD:
            return x, lam, ev, dict(iterations=it, outer=outer, converged=True, note="")
        # round-off floor: the constraint no longer improves, already far below what matters
        stalls = stalls + 1 if res_c > 0.5 * best_c else 0
        best_c = min(best_c, res_c)
        if stalls >= 4 and res_c < 1e3 * TOL_CONS:
            return x, lam, ev, dict(iterations=it, outer=outer, converged=True,
                                    note=f"constraint at its round-off floor {res_c:.1e}")
        lam_g += K_CLOSE * ev["g"] if closure else 0.0
        lam_chi += K_CHI * cchi
    raise SolveError(f"the multipliers did not converge (|c| {res_c:.2e})")


# --------------------------------------------------------------------------------------------
# one window, a landscape

def solve_window(P: Params, chi_target: float, n: int = N_DEFAULT, x0=None, G0=None, verbose=False):
    """The constrained minimum at chi = chi_target, from the wrapped start (or from x0 on G0,
    e.g. a neighbouring window's state); the grid is rebuilt around the measured contact line
    until that line moves by less than a quarter of the grading width."""
    t0 = time.perf_counter()
    width = grid_width(P)
    if x0 is None:
        x, G = start_state(P, chi_target, n)
    else:
        x, G = x0, G0
        if G.n != n or G.width != width:
            sc = contact_line(x, P, G)
            x, G = regrid(x, G, n, sc if np.isfinite(sc) else G.sc, width)
    iters = 0
    notes = []
    for rnd in range(5):
        x, lam, ev, info = solve_constrained(x, P, G, chi_target, verbose=verbose)
        iters += info["iterations"]
        if info["note"]:
            notes.append(info["note"])
        sc = contact_line(x, P, G)
        if not np.isfinite(sc) or abs(sc - G.sc) <= 0.25 * width:
            break
        x, G = regrid(x, G, n, sc, width)
    res = window_summary(x, lam, ev, P, G, chi_target)
    res.update(iterations=iters, regrids=rnd, wall_s=time.perf_counter() - t0, x=x, grid=G,
               note="; ".join(notes))
    return res


def window_summary(x, lam, ev, P: Params, G: Grid, chi_target):
    c = ev["cache"]
    N = G.n
    h, rb, zb = c["h"][0], c["rb"][0], c["zb"][0]
    area_w = h * rb
    z_centroid = float(np.sum(area_w * zb) / np.sum(area_w))
    lam_chi = float(lam[-1]) if chi_target is not None else float("nan")
    d = c["D"][0] - P.rp
    sc = contact_line(x, P, G)
    s_mid = 0.5 * (G.t[1:] + G.t[:-1]) * x[N - 1]
    if np.isfinite(sc):
        rc = float(np.interp(sc, s_mid, rb))
        zc = float(np.interp(sc, s_mid, zb))
        theta = math.atan2(rc, -zc if P.side == "outside" else zc)
        chi_geom = 0.5 * (1.0 - math.cos(theta))
        inside = s_mid < sc
        d_contact = float(np.sum((area_w * d)[inside]) / np.sum(area_w[inside]))
    else:
        chi_geom, d_contact = float("nan"), float("nan")
    return dict(
        rp=P.rp, side=P.side, rho=P.rho, n=N, chi_target=chi_target, chi=ev["chi"],
        E_total=ev["E"] / NORM, E_b=ev["Eb"] / NORM, E_a=ev["Ea"], E_ad=ev["Ead"],
        E_a_norm=ev["Ea"] / NORM, E_ad_norm=ev["Ead"] / NORM,
        area=ev["A"], length=float(x[N - 1]), z_pole=float(x[N]),
        zp_rel=-z_centroid,          # particle centre minus the membrane's area centroid (along z)
        slope=-lam_chi / NORM,       # dE_total/dchi* / (8 pi kb), from the multiplier
        d_min=float(np.min(d)), s_contact=sc,
        chi_geom=chi_geom,           # (1 - cos theta_c)/2, theta_c the contact line's polar angle
        d_contact=d_contact,         # area-mean d over the contact zone (pole to contact line)
        r_neck=_neck_radius(rb, d, P),
    )


def _neck_radius(rb, d, P: Params) -> float:
    """The first local minimum of r on the free membrane after the contact line (nan: none)."""
    far = np.nonzero(d > 2.0 * P.rho)[0]
    if len(far) == 0:
        return float("nan")
    seg = rb[far[0]:]
    j = np.nonzero((seg[1:-1] <= seg[:-2]) & (seg[1:-1] <= seg[2:]))[0]
    return float(seg[j[0] + 1]) if len(j) else float("nan")


def landscape(P: Params, targets, n=N_DEFAULT, sweeps=True, verbose=False):
    """Each window from its own wrapped start and, with sweeps, by continuation from the
    neighbouring window upwards and downwards in chi*; each row keeps the lowest E_total and
    says where it came from and how far the highest other state found lies above it (the
    constrained minimum can have more than one branch)."""
    cands = []
    for chi in targets:
        try:
            res = solve_window(P, chi, n, verbose=verbose)
            res["origin"] = "start"
            cands.append([res])
        except SolveError as err:
            print(f"  chi* = {chi}: the wrapped start failed ({err})", file=sys.stderr)
            cands.append([])
    if sweeps and len(targets) > 1:
        for order, tag in ((range(len(targets)), "up"), (range(len(targets) - 1, -1, -1), "down")):
            prev = None
            for i in order:
                if prev is not None:
                    try:
                        res = solve_window(P, targets[i], n, x0=prev["x"], G0=prev["grid"],
                                           verbose=verbose)
                        res["origin"] = tag
                        cands[i].append(res)
                        prev = res
                        continue
                    except SolveError as err:
                        print(f"  chi* = {targets[i]}: continuation {tag} failed ({err})",
                              file=sys.stderr)
                prev = min(cands[i], key=lambda r: r["E_total"]) if cands[i] else None
    rows = []
    for chi, cs in zip(targets, cands):
        if not cs:
            raise SolveError(f"chi* = {chi}: no solution from any start")
        best = min(cs, key=lambda r: r["E_total"])
        best = dict(best)
        best["branch_gap"] = max(r["E_total"] for r in cs) - best["E_total"]
        best["wall_s"] = sum(r["wall_s"] for r in cs)
        best["iterations"] = sum(r["iterations"] for r in cs)
        others = []
        for r in sorted(cs, key=lambda r: r["E_total"]):
            if r["E_total"] - best["E_total"] > 1e-6 and all(
                    abs(r["E_total"] - o["E_total"]) > 1e-6 for o in others):
                others.append(r)
        best["others"] = others
        best["candidates"] = cs
        rows.append(best)
    return rows


def pressed(r) -> bool:
    """A state whose contact zone sits, on average, inside the particle (d < 0): chi is lowered
    by pressing the membrane into the soft repulsive side of the Morse well rather than by
    unwrapping (R_p = 0.4 outside above chi* ~ 0.7)."""
    return bool(np.isfinite(r["d_contact"]) and r["d_contact"] < 0.0)


def adhered_branch(rows):
    """For each window the lowest state that is not pressed (None where every state is)."""
    out = []
    for r in rows:
        ok = [c for c in r.get("candidates", [r]) if not pressed(c)]
        out.append(min(ok, key=lambda c: c["E_total"]) if ok else None)
    return out


def extremum(rows, kind="max"):
    """The landscape's interior maximum (or minimum): where the multiplier slope dE/dchi*
    changes sign between two neighbouring windows of the same kind (not one pressed and one
    not), the cubic Hermite interpolant of (E, slope) there. Returns (chi, E/8 pi kb) or None."""
    want = -1.0 if kind == "max" else 1.0
    for a, b in zip(rows[:-1], rows[1:]):
        if a is None or b is None or pressed(a) != pressed(b):
            continue
        if np.sign(a["slope"]) == -want and np.sign(b["slope"]) == want:
            x0, x1 = a["chi_target"], b["chi_target"]
            hh = x1 - x0
            xs = np.linspace(x0, x1, 2001)
            t = (xs - x0) / hh
            h00, h10 = 2 * t**3 - 3 * t**2 + 1, t**3 - 2 * t**2 + t
            h01, h11 = -2 * t**3 + 3 * t**2, t**3 - t**2
            E = h00 * a["E_total"] + h10 * hh * a["slope"] + h01 * b["E_total"] + h11 * hh * b["slope"]
            i = int(np.argmax(E) if kind == "max" else np.argmin(E))
            return float(xs[i]), float(E[i])
    return None


# --------------------------------------------------------------------------------------------
# verification

def free_sphere(n: int = 200):
    """No particle: minimise E_b + E_a from a pear-shaped start (psi = pi t + 0.3 sin 2 pi t, a
    uniform grid, the north pole fixed since a free vesicle can translate). Returns
    E_b/8 pi kb, E_a, A, Newton steps."""
    P = Params(u=0.0)
    G = make_grid(n, 1.0, None, 1.0)
    psi = math.pi * G.t + 0.3 * np.sin(2.0 * math.pi * G.t)
    x = np.concatenate([psi[1:-1], [math.pi, 0.0]])
    x, lam, ev, info = solve_constrained(x, P, G, None, free=np.arange(len(x) - 1))
    return ev["Eb"] / NORM, ev["Ea"], ev["A"], info["iterations"]


def grid_doubling(P: Params, chi: float, ns=(100, 200, 400)):
    """E_total/8 pi kb at chi* on grids N, 2N, 4N: one grid function (graded about the contact
    line found on the finest grid), so h halves everywhere. Observed order and Richardson value."""
    base = solve_window(P, chi, ns[-1])
    vals = []
    for n in ns[:-1]:
        x, G = regrid(base["x"], base["grid"], n, base["grid"].sc, base["grid"].width)
        x, lam, ev, info = solve_constrained(x, P, G, chi)
        vals.append(window_summary(x, lam, ev, P, G, chi))
    vals.append(base)
    E = np.array([v["E_total"] for v in vals])
    Eb = np.array([v["E_b"] for v in vals])
    order = math.log(abs(E[-3] - E[-2]) / abs(E[-2] - E[-1]), 2.0)
    rich = E[-1] + (E[-1] - E[-2]) / (2.0 ** order - 1.0)
    return dict(ns=list(ns), E_total=E.tolist(), E_b=Eb.tolist(), order=order, richardson=float(rich))


def slope_check(P: Params, chi: float = 0.5, dchi: float = 0.01, n: int = N_DEFAULT):
    """The multiplier's slope against a central difference of the landscape."""
    mid = solve_window(P, chi, n)
    lo = solve_window(P, chi - dchi, n, x0=mid["x"], G0=mid["grid"])
    hi = solve_window(P, chi + dchi, n, x0=mid["x"], G0=mid["grid"])
    return mid["slope"], (hi["E_total"] - lo["E_total"]) / (2.0 * dchi)


def sharp_limit(P: Params, chis=(0.3, 0.5, 0.7), rhos=RHOS_SHARP, n=N_DEFAULT):
    """E_total, E_b and the slope at each chi* for rho halving, extrapolated to rho -> 0 two
    ways: a + b rho^p through the last three, a + b sqrt(rho) + c rho by least squares through
    all four. Each rho is solved from the wrapped start and by continuation from the previous
    rho, keeping the lowest state of the kind (adhered or pressed) found at the first rho; rows
    whose kind still changes with rho are flagged by the printout and not extrapolated."""
    table = []
    for chi in chis:
        vals, prev, want_pressed = [], None, None
        for rho in rhos:
            Pr = dataclasses.replace(P, rho=rho)
            cands = []
            for x0, G0 in ((None, None), (None, None) if prev is None else (prev["x"], prev["grid"])):
                try:
                    cands.append(solve_window(Pr, chi, n, x0=x0, G0=G0))
                except SolveError:
                    pass
                if prev is None:
                    break
            if not cands:
                raise SolveError(f"chi* = {chi}, rho = {rho}: no solution")
            if want_pressed is None:
                want_pressed = all(pressed(c) for c in cands)
            same = [c for c in cands if pressed(c) == want_pressed] or cands
            r = min(same, key=lambda c: c["E_total"])
            vals.append(r)
            prev = r
        row = dict(chi=chi, rhos=list(rhos), rows=vals, pressed=want_pressed)
        for key in ("E_total", "E_b", "slope"):
            v = np.array([r[key] for r in vals])
            row[key] = v
            row["pow_" + key] = extrapolate(rhos, v)
            row["sqrt_" + key] = extrapolate_sqrt(rhos, v)
        table.append(row)
    return table


def extrapolate(rhos, vals):
    """a + b rho^p through the last three points (rho halving): returns (a, p)."""
    v1, v2, v3 = vals[-3], vals[-2], vals[-1]
    q = (v1 - v2) / (v2 - v3) if v2 != v3 else float("nan")
    if not np.isfinite(q) or q <= 1.0:
        return float(v3), float("nan")
    p = math.log(q, rhos[-3] / rhos[-2])
    if not 0.1 < p < 4.0:
        return float(v3), float("nan")
    return float(v3 - (v2 - v3) / (q - 1.0)), float(p)


def extrapolate_sqrt(rhos, vals):
    """a of the least-squares a + b sqrt(rho) + c rho."""
    r = np.asarray(rhos, float)
    M = np.stack([np.ones_like(r), np.sqrt(r), r], axis=1)
    return float(np.linalg.lstsq(M, np.asarray(vals, float), rcond=None)[0][0])


# --------------------------------------------------------------------------------------------
# CLI

COLUMNS = ["chi_target", "chi", "E_total", "E_b", "E_a", "E_ad", "E_a_norm", "E_ad_norm", "slope",
           "zp_rel", "z_pole", "length", "area", "chi_geom", "d_contact", "d_min", "r_neck",
           "origin", "branch_gap", "n", "iterations", "wall_s", "note"]


def print_table(rows, title):
    print(f"\n### {title}\n")
    print("| chi* | chi | E_total/8pi kb | E_b/8pi kb | E_a | E_ad | dE/dchi* /8pi kb | z_p - z_c "
          "| chi_geom | d contact | neck r | from | others +dE | s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['chi_target']:.2f} | {r['chi']:.4f} | {r['E_total']:.4f} | {r['E_b']:.4f} | "
              f"{r['E_a']:.1e} | {r['E_ad']:.5f} | {r['slope']:+.3f} | {r['zp_rel']:.4f} | "
              f"{r['chi_geom']:.3f} | {r['d_contact']:+.4f} | {r['r_neck']:.3f} | "
              f"{r.get('origin', '')} | {r.get('branch_gap', 0.0):.4f} | {r['wall_s']:.1f} |")
    for kind in ("max", "min"):
        ext = extremum(rows, kind)
        if ext:
            print(f"\ninterior {kind}imum (Hermite on E and the multiplier slope): "
                  f"E_total/8pi kb = {ext[1]:.4f} at chi = {ext[0]:.3f}")
    if any(pressed(r) for r in rows):
        adh = adhered_branch(rows)
        print("\npressed states (d contact < 0) at chi* = "
              + ", ".join(f"{r['chi_target']:.2f}" for r in rows if pressed(r))
              + "; the adhered branch: "
              + ", ".join(f"{r['chi_target']:.2f}: " + (f"{a['E_total']:.4f}" if a else "none")
                          for r, a in zip(rows, adh)))
        for kind in ("max", "min"):
            ext = extremum(adh, kind)
            if ext:
                print(f"adhered branch's interior {kind}imum: E_total/8pi kb = {ext[1]:.4f} "
                      f"at chi = {ext[0]:.3f}")
    for r in rows:
        for o in r.get("others", []):
            print(f"other branch at chi* = {r['chi_target']:.2f} ({o['origin']}): E_total/8pi kb = "
                  f"{o['E_total']:.4f}, E_b/8pi kb = {o['E_b']:.4f}, chi_geom = {o['chi_geom']:.3f}, "
                  f"d contact = {o['d_contact']:+.4f}, z_p - z_c = {o['zp_rel']:.4f}")


def write_csv(rows, path):
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    keys = ["rp", "side", "rho"] + COLUMNS
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(keys)
        for r in rows:
            w.writerow([r.get(k, "") for k in keys])
    print(f"\nwrote {path}")


def parse_targets(spec: str):
    if ":" in spec:
        a, b, c = (float(v) for v in spec.split(":"))
        k = int(round((b - a) / c))
        return [round(a + i * c, 10) for i in range(k + 1)]
    return [float(v) for v in spec.split(",")]


def run_verify(args):
    print("\n### Verification\n")
    t0 = time.perf_counter()
    prev = None
    for N in (50, 100, 200, 400):
        eb, ea, A, it = free_sphere(N)
        rate = "" if prev is None else f", error ratio {prev / (eb - 1):.2f}"
        print(f"1. free sphere N = {N}: E_b/8pi kb = {eb:.10f} (error {eb - 1:+.2e}{rate}), "
              f"E_a = {ea:.1e}, A - A0 = {A - A0:+.1e}, {it} Newton steps")
        prev = eb - 1
    print(f"   ({time.perf_counter() - t0:.1f} s)")
    P = Params(rp=args.radius, side=args.side, rho=args.rho)
    for ns in ((100, 200, 400), (200, 400, 800)):
        t0 = time.perf_counter()
        gd = grid_doubling(P, 0.5, ns=ns)
        print(f"2. grid doubling, R_p = {P.rp} {P.side}, chi* = 0.5, N = {gd['ns']}: E_total/8pi kb = "
              + ", ".join(f"{e:.7f}" for e in gd["E_total"])
              + "; E_b/8pi kb = " + ", ".join(f"{e:.7f}" for e in gd["E_b"])
              + f"; observed order {gd['order']:.2f}; Richardson {gd['richardson']:.7f}; "
              f"N -> 2N change {abs(gd['E_total'][-2] - gd['E_total'][-3]):.1e} and "
              f"{abs(gd['E_total'][-1] - gd['E_total'][-2]):.1e} ({time.perf_counter() - t0:.1f} s)")
    t0 = time.perf_counter()
    s_lam, s_fd = slope_check(P, 0.5)
    print(f"3. slope at chi* = 0.5: multiplier {s_lam:+.5f}, central difference (+-0.01) {s_fd:+.5f} "
          f"({time.perf_counter() - t0:.1f} s)")
    for side in ("outside", "inside"):
        Ps = dataclasses.replace(P, side=side)
        for chi in (0.01, 0.05, 0.95, 0.99):
            r = solve_window(Ps, chi, args.n)
            print(f"4. limit, R_p = {P.rp} {side}, chi* = {chi}: E_b/8pi kb = {r['E_b']:.4f}, "
                  f"E_total/8pi kb = {r['E_total']:.4f}, chi_geom = {r['chi_geom']:.3f}, "
                  f"neck r = {r['r_neck']:.3f}")


def run_sharp(args, radii):
    out = []
    targets = parse_targets(args.targets)
    for rp in radii:
        for side in ("outside", "inside"):
            P = Params(rp=rp, side=side)
            t0 = time.perf_counter()
            tab = sharp_limit(P, chis=targets, n=args.n)
            print(f"\n### Sharp-contact limit, R_p = {rp} {side}, N = {args.n} "
                  f"({time.perf_counter() - t0:.0f} s)\n")
            rhos = tab[0]["rhos"]
            print("| chi* | | " + " | ".join(f"rho = {r:g}" for r in rhos)
                  + " | rho -> 0: a + b rho^p (p) | a + b rho^0.5 + c rho |")
            print("|---|---|" + "---|" * (len(rhos) + 2))
            mixed = []
            for row in tab:
                row["mixed"] = any(pressed(r) != pressed(row["rows"][0]) for r in row["rows"])
                if row["mixed"]:
                    mixed.append(f"{row['chi']:.2f}")
                for key, lab in (("E_total", "E_total/8pi kb"), ("E_b", "E_b/8pi kb")):
                    a, p = row["pow_" + key]
                    marks = "".join("p" if pressed(r) else "a" for r in row["rows"])
                    lab += f" ({marks})" if "p" in marks else ""
                    tail = (" | - | - |" if row["mixed"] else
                            f" | {a:.4f} ({p:.2f}) | {row['sqrt_' + key]:.4f} |")
                    print(f"| {row['chi']:.2f} | {lab} | " + " | ".join(f"{v:.4f}" for v in row[key]) + tail)
                out.extend(row["rows"])
            if mixed:
                print(f"\n(a/p: adhered/pressed state at each rho) the state changes kind with rho at "
                      f"chi* = {', '.join(mixed)}: not extrapolated")
            for lab, pick in (("rho = 0.01", lambda row: (row["E_total"][0], row["slope"][0], row["rows"][0])),
                              ("rho -> 0 (sqrt fit)", lambda row: (row["sqrt_E_total"], row["sqrt_slope"],
                                                                    row["rows"][-1]))):
                ext_rows = []
                for row in tab:
                    if row["mixed"] and lab != "rho = 0.01":
                        ext_rows.append(None)
                        continue
                    e, sl, ref = pick(row)
                    ext_rows.append(dict(chi_target=row["chi"], E_total=e, slope=sl,
                                         d_contact=ref["d_contact"]))
                for kind in ("max", "min"):
                    ext = extremum(ext_rows, kind)
                    if ext:
                        print(f"{lab}: interior {kind}imum E_total/8pi kb = {ext[1]:.4f} at chi = {ext[0]:.3f}")
            mid = tab[len(tab) // 2]
            r_small = mid["rows"][-1]
            r2 = solve_window(dataclasses.replace(P, rho=rhos[-1]), mid["chi"], 2 * args.n,
                              x0=r_small["x"], G0=r_small["grid"])
            print(f"grid check at rho = {rhos[-1]}, chi* = {mid['chi']}: N = {args.n}: "
                  f"{r_small['E_total']:.6f}, N = {2 * args.n}: {r2['E_total']:.6f}")
        write_csv(out, os.path.join(args.out, f"continuum_sharp_rp{rp}.csv"))
        out = []


def keep_heap():
    """glibc: serve the many short-lived ~1 MB temporaries from the heap instead of fresh mmaps
    (measured: half the wall time was page faults in the kernel). Script only; harmless where
    it does not apply."""
    try:
        import ctypes
        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt(-3, 1 << 30)   # M_MMAP_THRESHOLD
        libc.mallopt(-1, 1 << 30)   # M_TRIM_THRESHOLD
    except (OSError, AttributeError):
        pass


def main(argv=None):
    keep_heap()
    ap = argparse.ArgumentParser(description="Axisymmetric continuum reference landscapes "
                                 "(independent of jaxvesicle's code).")
    ap.add_argument("--radius", type=float, default=0.3)
    ap.add_argument("--side", choices=["outside", "inside"], default="outside")
    ap.add_argument("--targets", default="0.1:0.9:0.1", help="start:stop:step or a comma list")
    ap.add_argument("--n", type=int, default=N_DEFAULT, help="segments of the generating curve")
    ap.add_argument("--rho", type=float, default=RHO)
    ap.add_argument("--out", default="runs/continuum")
    ap.add_argument("--all", action="store_true", help="R_p = 0.2, 0.3, 0.4, outside and inside")
    ap.add_argument("--sharp", action="store_true",
                    help="rho = 0.01, 0.005, 0.0025, 0.00125 at the targets, both sides (with --all: "
                         "all three radii)")
    ap.add_argument("--verify", action="store_true",
                    help="free sphere, grid doubling, slope, chi -> 0 and chi -> 1")
    ap.add_argument("--no-sweeps", action="store_true",
                    help="each window from its own wrapped start only (no continuation sweeps)")
    ap.add_argument("--verbose", action="store_true")
    args = ap.parse_args(argv)
    if args.verify:
        run_verify(args)
    if args.sharp:
        run_sharp(args, (0.2, 0.3, 0.4) if args.all else (args.radius,))
    if args.verify or args.sharp:
        return
    targets = parse_targets(args.targets)
    cases = ([(rp, side) for side in ("outside", "inside") for rp in (0.2, 0.3, 0.4)]
             if args.all else [(args.radius, args.side)])
    t_all = time.perf_counter()
    for rp, side in cases:
        P = Params(rp=rp, side=side, rho=args.rho)
        t0 = time.perf_counter()
        rows = landscape(P, targets, args.n, sweeps=not args.no_sweeps, verbose=args.verbose)
        print_table(rows, f"R_p = {rp} {side}, rho = {args.rho}, N = {args.n} "
                          f"({time.perf_counter() - t0:.1f} s)")
        write_csv(rows, os.path.join(args.out, f"continuum_rp{rp}_{side}_rho{args.rho}.csv"))
    if len(cases) > 1:
        print(f"\n{len(cases)} landscapes in {time.perf_counter() - t_all:.0f} s")


if __name__ == "__main__":
    main()
