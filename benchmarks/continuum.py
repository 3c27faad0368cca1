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
segment midpoint. Second order in h (measured below). Unknowns: psi_1..psi_{N-1}, L, z0.
The closure r(L) = 0 is an equality constraint; so that r stays positive at both poles while it
is not yet met, r_i = R_i - t_i R_N with R_i the cumulative sum from the north pole (this only
changes the functions off the constraint surface).

Constraint chi = chi* is exact: an equality constraint with a Lagrange multiplier lambda. The
constrained minimum is found by Newton's method on the KKT equations (sequential quadratic
programming): analytic gradients (hand-written reverse mode), the exact Hessian of the Lagrangian
by complex-step differentiation of that gradient, a reduced-Hessian shift when it is not
positive definite, an l1 merit line search with second-order correction. Converged means the
gradient of the Lagrangian below 1e-10 and the constraints below 1e-12. The multiplier is the
landscape's slope: dE_total/dchi* = -lambda (printed, and checked against finite differences).

Grid: node density proportional to 1 + A / (1 + ((s - s_c)/w)^2), s_c the contact line (where
d first exceeds rho from the pole), w = 1.5 sqrt(rho R_p) (the width of the peeling zone), A = 30.
After each solve the contact line is measured and, if it moved by more than w/4, the grid is
rebuilt there and the solve repeated.

Run from the repository root:

    python benchmarks/continuum.py                       # R_p = 0.3 outside, chi* = 0.1..0.9
    python benchmarks/continuum.py --radius 0.2 --side inside --n 600
    python benchmarks/continuum.py --all                 # R_p = 0.2, 0.3, 0.4, in and out
    python benchmarks/continuum.py --verify              # free sphere, grid doubling, slopes
    python benchmarks/continuum.py --sharp               # rho -> 0 at a few chi*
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

GRID_PEAK = 30.0      # A: node density at the contact line / far density - 1
GRID_WIDTH = 1.5      # w = GRID_WIDTH * sqrt(rho R_p)
TOL_GRAD = 1e-10
TOL_CONS = 1e-12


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

def _forward(X, P: Params, G: Grid):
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


def evaluate(x, P: Params, G: Grid):
    """Energies, constraint values and their gradients at one point x (real, shape (N+1,))."""
    c = _forward(x[None, :], P, G)
    gE = _backward(c, P, G, 1.0, 1.0, 1.0, 0.0)[0]
    gad = _backward(c, P, G, 0.0, 0.0, 1.0, 0.0)[0]
    gg = _backward(c, P, G, 0.0, 0.0, 0.0, 1.0)[0]
    out = {k: float(c[k][0]) for k in ("Eb", "Ea", "Ead", "A", "g")}
    out["E"] = out["Eb"] + out["Ea"] + out["Ead"]
    out["chi"] = -out["Ead"] / P.chi_norm
    out["rb_min"] = float(np.min(c["rb"][0]))
    out.update(gE=gE, gad=gad, gg=gg, cache=c)
    return out


def lagrangian_hessian(x, P: Params, G: Grid, free, wad: float, wg: float, eps: float = 1e-30):
    """Exact Hessian (free x free) of E_b + E_a + wad E_ad + wg r_N by complex step."""
    k = len(free)
    X = np.tile(x.astype(complex), (k, 1))
    X[np.arange(k), free] += 1j * eps
    c = _forward(X, P, G)
    gr = _backward(c, P, G, 1.0, 1.0, wad, wg)
    H = gr.imag[:, free] / eps
    return 0.5 * (H + H.T)


# --------------------------------------------------------------------------------------------
# a wrapped start: contact arc on the particle, a neck arc, a spherical mother vesicle

def _arc_curve(P: Params, chi: float, rn_frac: float = 0.5):
    """Breakpoints (s, psi) of a piecewise-circular generating curve wrapped to about chi, its
    north-pole height z0 (particle centre at the origin) and the contact-line arclength."""
    a = P.rp
    sgn = -1.0 if P.side == "outside" else 1.0
    theta = math.acos(1.0 - 2.0 * min(max(chi, 1e-3), 0.999))
    rn = rn_frac * a
    s1 = a * theta
    psi1 = sgn * theta
    # the neck arc (curvature -sgn / rn) is tangent to the particle from outside
    cx = (a + rn) * math.sin(theta)

    def build(phi):
        # neck: psi from psi1 to phi with curvature -sgn/rn -> length rn |phi - psi1|
        s2 = s1 + rn * abs(phi - psi1)
        # end of the neck: centre_neck - sgn rn (sin psi, cos psi)
        r2 = cx - sgn * rn * math.sin(phi)
        rm = r2 / math.sin(phi)
        Ltot = s2 + rm * (math.pi - phi)
        return [(0.0, 0.0), (s1, psi1), (s2, phi), (Ltot, math.pi)], r2, rm

    def area(phi):
        bps, r2, rm = build(phi)
        if r2 <= 0 or rm <= 0:
            return float("inf")
        s = np.linspace(0.0, bps[-1][0], 20001)
        psi = np.interp(s, [b[0] for b in bps], [b[1] for b in bps])
        r = np.concatenate([[0.0], np.cumsum(np.diff(s) * np.cos(0.5 * (psi[1:] + psi[:-1])))])
        return 2.0 * math.pi * np.trapezoid(r, s)

    lo, hi = 1e-3, 0.5 * math.pi
    f = lambda p: area(p) - P.a0
    if f(lo) * f(hi) > 0:
        raise RuntimeError(f"no wrapped start for chi = {chi}")
    phi = optimize.brentq(f, lo, hi, xtol=1e-12)
    bps, _, _ = build(phi)
    z0 = -a if P.side == "outside" else a   # the pole at the particle's bottom / top
    return bps, z0, s1


def _start_from_arcs(P: Params, chi_geom: float, n: int):
    bps, z0, sc = _arc_curve(P, chi_geom)
    L = bps[-1][0]
    width = GRID_WIDTH * math.sqrt(P.rho * P.rp)
    G = make_grid(n, L, sc, width)
    psi = np.interp(G.t * L, [b[0] for b in bps], [b[1] for b in bps])
    return np.concatenate([psi[1:-1], [L, z0]]), G


def start_state(P: Params, chi: float, n: int):
    """The arc start whose chi (Morse tails included) equals chi: its contact angle is found by
    root finding, so that Newton starts on (or next to) the constraint surface."""
    def f(cg):
        x, G = _start_from_arcs(P, cg, n)
        return evaluate(x, P, G)["chi"] - chi
    try:
        lo, hi = 1e-3, 0.999
        cg = optimize.brentq(f, lo, hi, xtol=1e-6) if f(lo) < 0 < f(hi) else chi
    except (RuntimeError, ValueError):
        cg = chi
    return _start_from_arcs(P, cg, n)


def regrid(x, G: Grid, n: int, sc: float, width: float):
    N = G.n
    L = x[N - 1]
    psi = np.concatenate([[0.0], x[: N - 1], [math.pi]])
    G2 = make_grid(n, L, sc, width)
    psi2 = np.interp(G2.t * L, G.t * L, psi)
    return np.concatenate([psi2[1:-1], x[N - 1 :]]), G2


def contact_line(x, P: Params, G: Grid) -> float:
    """Arclength where d first exceeds rho, walking from the north pole (nan: no contact)."""
    c = _forward(x[None, :], P, G)
    d = c["D"][0] - P.rp
    s_mid = 0.5 * (G.t[1:] + G.t[:-1]) * x[G.n - 1]
    idx = np.nonzero(d > P.rho)[0]
    if len(idx) == 0 or idx[0] == 0:
        return float("nan")
    i = idx[0]
    return float(np.interp(P.rho, [d[i - 1], d[i]], [s_mid[i - 1], s_mid[i]]))


# --------------------------------------------------------------------------------------------
# SQP / Newton on the KKT equations

class SolveError(RuntimeError):
    pass


def solve_kkt(x, P: Params, G: Grid, chi_target: float | None, free=None, closure=True,
              maxit: int = 300, verbose: bool = False):
    """Minimise E_b + E_a + E_ad subject to r(L) = 0 and (if chi_target) chi = chi_target."""
    x = x.astype(float).copy()
    n = len(x)
    free = np.arange(n) if free is None else np.asarray(free)

    def cons(ev):
        c, J = [], []
        if closure:
            c.append(ev["g"])
            J.append(ev["gg"][free])
        if chi_target is not None:
            c.append(ev["chi"] - chi_target)
            J.append(-ev["gad"][free] / P.chi_norm)
        return np.array(c), (np.array(J) if J else np.zeros((0, len(free))))

    def merit(ev, nu):
        c, _ = cons(ev)
        return ev["E"] + nu * np.sum(np.abs(c))

    def ok(ev):
        return ev["rb_min"] > 0 and np.isfinite(ev["E"])

    ev = evaluate(x, P, G)
    if not ok(ev):
        raise SolveError("start state is not valid (r <= 0)")
    c, J = cons(ev)
    m = len(c)
    gE = ev["gE"][free]
    lam = np.linalg.lstsq(J.T, -gE, rcond=None)[0] if m else np.zeros(0)
    nu = 2.0 * (np.max(np.abs(lam)) if m else 0.0) + 1e-3
    mu, beta = 0.0, 1.0     # Levenberg-Marquardt damping; fraction of the constraint step
    hist = []
    for it in range(maxit):
        c, J = cons(ev)
        gE = ev["gE"][free]
        gL = gE + J.T @ lam
        res_g, res_c = np.max(np.abs(gL)), (np.max(np.abs(c)) if m else 0.0)
        hist.append((it, ev["E"], res_g, res_c))
        if verbose:
            print(f"  it {it:3d} E {ev['E']:.12f} chi {ev['chi']:.6f} |gL| {res_g:.2e} |c| {res_c:.2e}")
        if res_g < TOL_GRAD and res_c < TOL_CONS:
            return x, lam, ev, dict(iterations=it, converged=True, hist=hist)
        wad, wg = 1.0, 0.0
        k = 0
        if closure:
            wg = lam[k]
            k += 1
        if chi_target is not None:
            wad = 1.0 - lam[k] / P.chi_norm
        H = lagrangian_hessian(x, P, G, free, wad, wg)
        dscale = np.maximum(np.abs(np.diag(H)), 1e-8 * np.max(np.abs(np.diag(H))))
        # reduced Hessian (on the tangent space of the constraints)
        if m:
            Q, _ = np.linalg.qr(J.T, mode="complete")
            Zb = Q[:, m:]
            Hr = Zb.T @ H @ Zb
            Dr = (Zb.T * dscale) @ Zb
        else:
            Hr, Dr = H, np.diag(dscale)
        nf = len(free)
        accepted = False
        for _ in range(60):
            # Levenberg-Marquardt damping mu: H + mu diag|H| positive definite on the tangent space
            try:
                np.linalg.cholesky(Hr + mu * Dr)
            except np.linalg.LinAlgError:
                mu = max(4.0 * mu, 1e-6)
                continue
            K = np.zeros((nf + m, nf + m))
            K[:nf, :nf] = H + np.diag(mu * dscale)
            K[:nf, nf:] = J.T
            K[nf:, :nf] = J
            sol = np.linalg.solve(K, -np.concatenate([gE, beta * c]))
            p, lam_new = sol[:nf], sol[nf:]
            if m and mu == 0.0 and beta == 1.0:
                nu = max(nu, 2.0 * np.max(np.abs(lam_new)) + 1e-6)
            phi0 = merit(ev, nu)
            dphi = gE @ p - nu * beta * np.sum(np.abs(c))
            for alpha in (1.0, 0.5, 0.25):
                xt = x.copy()
                xt[free] += alpha * p
                evt = evaluate(xt, P, G)
                if ok(evt) and merit(evt, nu) <= phi0 + 1e-4 * alpha * min(dphi, 0.0):
                    accepted = True
                    break
                if alpha == 1.0 and ok(evt) and m:
                    # second-order correction (Maratos effect)
                    ct, _ = cons(evt)
                    xs = xt.copy()
                    xs[free] += -J.T @ np.linalg.solve(J @ J.T, ct)
                    evs = evaluate(xs, P, G)
                    if ok(evs) and merit(evs, nu) <= phi0 + 1e-4 * min(dphi, 0.0):
                        xt, evt = xs, evs
                        accepted = True
                        break
            if accepted:
                break
            # the linearised constraints (Morse: exponential in d) and the quadratic model are
            # both trusted too far: damp both
            mu = max(4.0 * mu, 1e-6)
            beta *= 0.5
        if not accepted:
            if res_g < 1e3 * TOL_GRAD and res_c < 1e3 * TOL_CONS:
                return x, lam, ev, dict(iterations=it, converged=True, hist=hist, note="line search floor")
            raise SolveError(f"line search failed at iteration {it} (|gL| {res_g:.2e}, |c| {res_c:.2e})")
        if verbose:
            print(f"     alpha {alpha:.2e} mu {mu:.2e} beta {beta:.2e} nu {nu:.2e} lam {lam_new} |p| {np.max(np.abs(p)):.2e}")
        mu = mu / 4.0 if alpha == 1.0 else mu
        if mu < 1e-10:
            mu = 0.0
        beta = min(1.0, 4.0 * beta)
        damped = mu > 0.0 or beta < 1.0 or alpha < 1.0
        x, ev = xt, evt
        if m:
            if damped:
                # the damped system's multipliers carry mu * beta * c: use least squares instead
                _, Jn = cons(ev)
                lam = np.linalg.lstsq(Jn.T, -ev["gE"][free], rcond=None)[0]
            else:
                lam = lam_new
            nu = max(nu, 2.0 * np.max(np.abs(lam)) + 1e-6)
        if np.max(np.abs(alpha * p)) < 1e-14 and res_g < 1e-6 and res_c < TOL_CONS:
            return x, lam, ev, dict(iterations=it, converged=True, hist=hist, note="step below 1e-14")
    raise SolveError(f"no convergence in {maxit} iterations (|gL| {res_g:.2e}, |c| {res_c:.2e})")


# --------------------------------------------------------------------------------------------
# one window, a landscape

def solve_window(P: Params, chi_target: float, n: int = 400, x0=None, G0=None, verbose=False):
    """Constrained minimum at chi = chi_target; regrid around the measured contact line."""
    t0 = time.perf_counter()
    if x0 is None:
        x, G = start_state(P, chi_target, n)
    else:
        x, G = x0, G0
        if G.n != n:
            x, G = regrid(x, G, n, G.sc, G.width)
    width = GRID_WIDTH * math.sqrt(P.rho * P.rp)
    iters = 0
    for rnd in range(4):
        x, lam, ev, info = solve_kkt(x, P, G, chi_target, verbose=verbose)
        iters += info["iterations"]
        sc = contact_line(x, P, G)
        if not np.isfinite(sc) or abs(sc - G.sc) <= 0.25 * width:
            break
        x, G = regrid(x, G, n, sc, width)
    res = window_summary(x, lam, ev, P, G, chi_target)
    res.update(iterations=iters, regrids=rnd, wall_s=time.perf_counter() - t0, x=x, grid=G)
    return res


def window_summary(x, lam, ev, P: Params, G: Grid, chi_target):
    c = ev["cache"]
    N = G.n
    h, rb, zb = c["h"][0], c["rb"][0], c["zb"][0]
    area_w = h * rb
    z_centroid = float(np.sum(area_w * zb) / np.sum(area_w))
    lam_chi = float(lam[-1]) if chi_target is not None else float("nan")
    d = c["D"][0] - P.rp
    return dict(
        rp=P.rp, side=P.side, rho=P.rho, n=N, chi_target=chi_target, chi=ev["chi"],
        E_total=ev["E"] / NORM, E_b=ev["Eb"] / NORM, E_a=ev["Ea"], E_ad=ev["Ead"],
        E_a_norm=ev["Ea"] / NORM, E_ad_norm=ev["Ead"] / NORM,
        area=ev["A"], length=float(x[N - 1]), z_pole=float(x[N]),
        zp_rel=-z_centroid,                     # particle centre minus membrane area centroid
        slope=-lam_chi / NORM,                  # dE_total/dchi* / (8 pi kb)
        d_min=float(np.min(d)), s_contact=contact_line(x, P, G),
        r_min_free=_neck_radius(x, P, G),
    )


def _neck_radius(x, P: Params, G: Grid) -> float:
    """Smallest r of the free membrane between the contact line and the equator-ish region."""
    c = _forward(x[None, :], P, G)
    d = c["D"][0] - P.rp
    rb = c["rb"][0]
    far = d > 2.0 * P.rho
    if not np.any(far):
        return float("nan")
    i0 = np.nonzero(far)[0][0]
    # first local minimum of r after the contact line
    seg = rb[i0:]
    for j in range(1, len(seg) - 1):
        if seg[j] <= seg[j - 1] and seg[j] <= seg[j + 1]:
            return float(seg[j])
    return float("nan")


def landscape(P: Params, targets, n=400, verbose=False):
    rows = []
    prev = None
    for chi in targets:
        try:
            res = solve_window(P, chi, n, verbose=verbose)
        except SolveError as err:
            if prev is None:
                raise
            # continuation from the neighbouring window
            print(f"  chi* = {chi}: fresh start failed ({err}); continuing from chi* = {prev['chi_target']}",
                  file=sys.stderr)
            res = solve_window(P, chi, n, x0=prev["x"], G0=prev["grid"], verbose=verbose)
            res["note"] = "continuation"
        rows.append(res)
        prev = res
    return rows


# --------------------------------------------------------------------------------------------
# verification

def free_sphere(n: int = 200):
    """No particle: minimise E_b + E_a from an ellipsoid-like start; returns (E_b/8 pi kb, E_a)."""
    P = Params(u=0.0)
    G = make_grid(n, 1.0, None, 1.0)
    # start: psi(s) = pi t + 0.3 sin(2 pi t) (a pear/ellipsoid-like curve), L chosen ~ pi
    t = G.t
    psi = math.pi * t + 0.3 * np.sin(2.0 * math.pi * t)
    x = np.concatenate([psi[1:-1], [math.pi, 0.0]])
    free = np.arange(len(x) - 1)       # z0 fixed: a free vesicle can translate
    x, lam, ev, info = solve_kkt(x, P, G, None, free=free)
    return ev["Eb"] / NORM, ev["Ea"], ev["A"], info["iterations"]


def grid_doubling(P: Params, chi: float, ns=(200, 400, 800)):
    """E_total/8 pi kb at chi* on grids N, 2N, 4N (same grid function, same contact line)."""
    vals = []
    base = solve_window(P, chi, ns[-1])
    sc, width = base["grid"].sc, base["grid"].width
    for n in ns:
        if n == ns[-1]:
            vals.append(base)
            continue
        x, G = regrid(base["x"], base["grid"], n, sc, width)
        x, lam, ev, info = solve_kkt(x, P, G, chi)
        vals.append(window_summary(x, lam, ev, P, G, chi))
    E = np.array([v["E_total"] for v in vals])
    Eb = np.array([v["E_b"] for v in vals])
    order = math.log(abs(E[0] - E[1]) / abs(E[1] - E[2]), 2.0) if abs(E[1] - E[2]) > 0 else float("inf")
    rich = E[2] + (E[2] - E[1]) / (2.0 ** order - 1.0) if np.isfinite(order) and order > 0 else E[2]
    return dict(ns=list(ns), E_total=E.tolist(), E_b=Eb.tolist(), order=order, richardson=float(rich))


def sharp_limit(P: Params, chis=(0.3, 0.5, 0.7), rhos=(0.01, 0.005, 0.0025, 0.00125), n=600):
    """Landscape values against rho, extrapolated to rho -> 0 by a fit a + b rho^p."""
    table = []
    for chi in chis:
        vals = []
        for rho in rhos:
            Pr = dataclasses.replace(P, rho=rho)
            vals.append(solve_window(Pr, chi, n))
        E = np.array([v["E_total"] for v in vals])
        Eb = np.array([v["E_b"] for v in vals])
        table.append(dict(chi=chi, rhos=list(rhos), rows=vals, E_total=E, E_b=Eb,
                          extrap_E=_extrapolate(rhos, E), extrap_Eb=_extrapolate(rhos, Eb)))
    return table


def _extrapolate(rhos, vals):
    """Fit the last three points (rho halving) with a + b rho^p: returns (a, p)."""
    v1, v2, v3 = vals[-3], vals[-2], vals[-1]
    q = (v1 - v2) / (v2 - v3) if v2 != v3 else float("nan")
    if not np.isfinite(q) or q <= 0:
        return float(v3), float("nan")
    p = math.log(q, rhos[-3] / rhos[-2])
    a = v3 - (v2 - v3) / (q - 1.0)
    return float(a), float(p)


# --------------------------------------------------------------------------------------------
# CLI

COLUMNS = ["chi_target", "chi", "E_total", "E_b", "E_a", "E_ad", "slope", "zp_rel", "z_pole",
           "length", "r_min_free", "d_min", "n", "iterations", "wall_s"]


def print_table(rows, title):
    print(f"\n### {title}\n")
    print("| chi* | chi | E_total/8pi kb | E_b/8pi kb | E_a | E_ad | dE/dchi* /8pi kb | z_p - z_centroid | neck r | iters | s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['chi_target']:.2f} | {r['chi']:.4f} | {r['E_total']:.4f} | {r['E_b']:.4f} | "
              f"{r['E_a']:.2e} | {r['E_ad']:.5f} | {r['slope']:+.3f} | {r['zp_rel']:.4f} | "
              f"{r['r_min_free']:.3f} | {r['iterations']} | {r['wall_s']:.1f} |")


def write_csv(rows, path):
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    keys = ["rp", "side", "rho"] + COLUMNS
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(keys)
        for r in rows:
            w.writerow([r.get(k) for k in keys])


def parse_targets(spec: str):
    if ":" in spec:
        a, b, c = (float(v) for v in spec.split(":"))
        k = int(round((b - a) / c))
        return [round(a + i * c, 10) for i in range(k + 1)]
    return [float(v) for v in spec.split(",")]


def run_verify(n):
    print("\n### Verification\n")
    for N in (100, 200, 400):
        eb, ea, A, it = free_sphere(N)
        print(f"free sphere N={N}: E_b/8pi kb = {eb:.10f} (error {eb - 1:+.2e}), E_a = {ea:.1e}, "
              f"A - A0 = {A - A0:+.1e}, {it} Newton iterations")
    P = Params(rp=0.3, side="outside")
    t0 = time.perf_counter()
    gd = grid_doubling(P, 0.5, ns=(n // 2, n, 2 * n))
    print(f"grid doubling, R_p = 0.3 outside, chi* = 0.5: N = {gd['ns']}: E_total/8pi kb = "
          + ", ".join(f"{e:.7f}" for e in gd["E_total"])
          + f"; E_b/8pi kb = " + ", ".join(f"{e:.7f}" for e in gd["E_b"])
          + f"; observed order {gd['order']:.2f}; Richardson {gd['richardson']:.7f} "
          f"({time.perf_counter() - t0:.1f} s)")
    return gd


def run_sharp(args):
    out = []
    for side in ("outside", "inside"):
        P = Params(rp=args.radius, side=side)
        t0 = time.perf_counter()
        tab = sharp_limit(P, n=max(args.n, 600))
        print(f"\n### Sharp-contact limit, R_p = {args.radius} {side} (N = {max(args.n, 600)}, "
              f"{time.perf_counter() - t0:.0f} s)\n")
        rhos = tab[0]["rhos"]
        print("| chi* | " + " | ".join(f"rho={r:g}" for r in rhos) + " | rho->0 (order p) |")
        print("|---|" + "---|" * (len(rhos) + 1))
        for row in tab:
            a, p = row["extrap_E"]
            print(f"| {row['chi']:.2f} E_total | " + " | ".join(f"{v:.4f}" for v in row["E_total"])
                  + f" | {a:.4f} (p={p:.2f}) |")
            a, p = row["extrap_Eb"]
            print(f"| {row['chi']:.2f} E_b | " + " | ".join(f"{v:.4f}" for v in row["E_b"])
                  + f" | {a:.4f} (p={p:.2f}) |")
            for v in row["rows"]:
                out.append(v)
    write_csv(out, os.path.join(args.out, f"sharp_rp{args.radius}.csv"))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--radius", type=float, default=0.3)
    ap.add_argument("--side", choices=["outside", "inside"], default="outside")
    ap.add_argument("--targets", default="0.1:0.9:0.1")
    ap.add_argument("--n", type=int, default=400, help="segments of the generating curve")
    ap.add_argument("--rho", type=float, default=RHO)
    ap.add_argument("--out", default="runs/continuum")
    ap.add_argument("--all", action="store_true", help="R_p = 0.2, 0.3, 0.4, outside and inside")
    ap.add_argument("--sharp", action="store_true", help="rho -> 0 at chi* = 0.3, 0.5, 0.7")
    ap.add_argument("--verify", action="store_true", help="free sphere and grid doubling")
    ap.add_argument("--verbose", action="store_true")
    args = ap.parse_args(argv)
    targets = parse_targets(args.targets)
    if args.verify:
        run_verify(args.n)
    if args.sharp:
        run_sharp(args)
    if args.verify or args.sharp:
        return
    cases = ([(rp, side) for side in ("outside", "inside") for rp in (0.2, 0.3, 0.4)]
             if args.all else [(args.radius, args.side)])
    for rp, side in cases:
        P = Params(rp=rp, side=side, rho=args.rho)
        t0 = time.perf_counter()
        rows = landscape(P, targets, args.n, verbose=args.verbose)
        wall = time.perf_counter() - t0
        print_table(rows, f"R_p = {rp} {side}, rho = {args.rho}, N = {args.n} ({wall:.1f} s)")
        write_csv(rows, os.path.join(args.out, f"continuum_rp{rp}_{side}_rho{args.rho}.csv"))


if __name__ == "__main__":
    main()
