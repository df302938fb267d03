"""Compiled planning: the warm-started iLQG replan of real-time MPC in a few numba kernels.

The same algorithm as ``dfsb.control.ilqg`` (Tassa 2014 / 2012: backward pass with the clamped
Newton step of one control, Levenberg-Marquardt ``mu``, batched line search) specialised to
``PlanningDynamics`` (history state, one control), a ``PenaltyCost`` running cost or the MPC's
``TaskCost`` (penalty + balance stage terms + the GP-variance risk, whose variance and gradient
stay torch, batched over the horizon) and a ``QuadraticTerminalCost``, with every per-step
operation compiled:

* one fused step: window, periodic wrap, the compiled GP mean (``CompiledMean``'s numpy form:
  features W P and their transforms, polynomial terms in weight space, RBF cross kernels), the
  ARX row and the shifts; optionally the mean's gradient in the window by hand-written reverse
  mode, so the rollout from the measured state and the Jacobians along it are one pass;
* the Jacobian kept in structured form F_k = S + e_theta g_k^T (S = [A B] the constant shift and
  ARX matrix, g_k the GP mean's gradient), so F'VF costs O(nnz(S) n + n^2) instead of O(n^3);
* the backward pass and the line-search rollouts (all step sizes) and costs, each candidate
  stopped once its running cost passes the plan's (every term is >= 0: the same search).

Why numba (measured on the seed-0 full SP model, 2000 RBF centres, one thread, thread CPU time):
the numpy step (``PlanningDynamics.step_numpy``) costs 127 us per call, mostly numpy's
per-operation overhead (~25 operations); here one GP-mean call costs 7.1 us (9.3 us with its
gradient) and the whole replan runs without Python per time step: 4.4 ms instead of 25.5 ms at
H = 100 (bench/mpc_speed.py; docs/swingup.md, docs/decisions.md).  A ``torch.compile``d step and
CasADi's generated C were not measured (both need a compiler at run time).  ``precision="mixed"``
computes the RBF cross kernel (centred products and exp) in float32: 13.4 -> 7.4 us per GP-mean
call on the current full-study model (30 RBF features), 9.0 -> 5.1 ms per replan (4.4-4.9 ms
with the pruned line search; bench/mpc_speed.py, CPU time under load).  Session 5: four features
per pass over the centres, the value-only path without the gradient's mask and copies, the
polynomial terms without the contraction stack, and the gradient's float32 products freed of
subnormals (a_i k_i < 1e-30 flushed: they made those dot products ~3x slower): one GP-mean call
7.7-8.8 -> 5.2-5.8 us, with its gradient 16.8-17.9 -> 9.7-9.9 us (docs/swingup.md).
"""

from __future__ import annotations

import math
import time

import numpy as np

from .costs import PenaltyCost, QuadraticTerminalCost, risk_terms
from .dynamics import PlanningDynamics
from .ilqg import ControlError, ILQGResult, line_search_pick

try:  # numba is a runtime dependency (pyproject); the import error is one clear line
    import numba as nb
except ImportError:  # pragma: no cover
    nb = None

__all__ = ["CompiledCatch", "CompiledPlanner"]

_FN_CODE = {None: 0, "sin": 1, "cos": 2, "tanh": 3, "abs": 4, "sign": 5}


def _njit(f=None, *, fastmath=False):
    if f is None:
        return lambda g: _njit(g, fastmath=fastmath)
    return nb.njit(cache=True, fastmath=fastmath, nogil=True)(f) if nb is not None else f


# reassociation lets LLVM vectorise the sums over centres and weights (rounding-level change)
_REASSOC = {"reassoc", "contract"}


# --------------------------------------------------------------------------- the GP mean

_LOG2E = 1.4426950408889634
_LN2_HI = 6.93147180369123816490e-01
_LN2_LO = 1.90821492927058770002e-10
_ROUND = 6755399441055744.0          # 1.5 * 2^52: x + _ROUND rounds x to an integer in the low bits


@_njit
def _vexp(x, n, tb):
    """x[:n] = exp(x[:n]) in place, vectorisable (libm's exp is not): 2^k p(r), k = round(x /
    ln 2), r = x - k ln 2 (Cody-Waite), p the degree-13 Taylor polynomial (|r| <= ln 2 / 2:
    relative error < 5e-16, a test), 2^k from the integer in the low bits of x / ln 2 + 1.5 2^52;
    exp(x) = 0 below -708 (libm: < 3e-308).  tb: scratch of length >= n."""
    ti = tb.view(np.int64)
    for i in range(n):
        x0 = x[i]
        xi = max(x0, -708.0)
        t = xi * _LOG2E + _ROUND
        k = t - _ROUND
        r = (xi - k * _LN2_HI) - k * _LN2_LO
        p = 1.0 + r * (1.0 + r * (0.5 + r * (1.0 / 6 + r * (1.0 / 24 + r * (1.0 / 120 + r * (
            1.0 / 720 + r * (1.0 / 5040 + r * (1.0 / 40320 + r * (1.0 / 362880 + r * (
                1.0 / 3628800 + r * (1.0 / 39916800 + r * (1.0 / 479001600))))))))))))
        x[i] = 0.0 if x0 < -708.0 else p
        tb[i] = t
    for i in range(n):
        ti[i] = (ti[i] - 0x4338000000000000 + 1023) << 52
    for i in range(n):
        x[i] *= tb[i]


_F = np.float32
_E32 = (_F(1.4426950408889634), _F(12582912.0), _F(0.693145751953125), _F(1.428606765330187e-06),
        _F(-87.0), _F(1.0), _F(0.5), _F(1.0 / 6), _F(1.0 / 24), _F(1.0 / 120), _F(1.0 / 720),
        _F(1.0 / 5040), _F(0.0))


@_njit
def _vexp32(x, n, tb):
    """float32 x[:n] = exp(x[:n]) in place, vectorisable: _vexp's method in single precision
    (Cody-Waite with ln 2 = hi + lo, the degree-7 Taylor polynomial on |r| <= ln 2 / 2, 2^k from
    the low bits of x / ln 2 + 1.5 2^23; relative error < 3e-7, a test); exp(x) = 0 below -87."""
    log2e, rnd, ln2hi, ln2lo, xmin, c1, c2, c3, c4, c5, c6, c7, zero = _E32
    ti = tb.view(np.int32)
    for i in range(n):
        x0 = x[i]
        xi = max(x0, xmin)
        t = xi * log2e + rnd
        k = t - rnd
        r = (xi - k * ln2hi) - k * ln2lo
        p = c1 + r * (c1 + r * (c2 + r * (c3 + r * (c4 + r * (c5 + r * (c6 + r * c7))))))
        x[i] = zero if x0 < xmin else p
        tb[i] = t
    for i in range(n):
        ti[i] = (ti[i] - 0x4B400000 + 127) << 23
    for i in range(n):
        x[i] *= tb[i]


@_njit(fastmath=_REASSOC)
def _dots32(t, B, bo, N, ds, out, o0):
    """out[o0 + j] = sum_i t[i] B[bo + j N + i] for j < ds, float32 products and sums, four
    rows per pass over t (the gradient's sums over the centres in ``_mean``'s mixed mode)."""
    j = 0
    while j + 4 <= ds:
        B0 = B[bo + j * N:bo + (j + 1) * N]
        B1 = B[bo + (j + 1) * N:bo + (j + 2) * N]
        B2 = B[bo + (j + 2) * N:bo + (j + 3) * N]
        B3 = B[bo + (j + 3) * N:bo + (j + 4) * N]
        d0 = np.float32(0.0)
        d1 = np.float32(0.0)
        d2 = np.float32(0.0)
        d3 = np.float32(0.0)
        for i in range(N):
            ti = t[i]
            d0 += ti * B0[i]
            d1 += ti * B1[i]
            d2 += ti * B2[i]
            d3 += ti * B3[i]
        out[o0 + j] = d0
        out[o0 + j + 1] = d1
        out[o0 + j + 2] = d2
        out[o0 + j + 3] = d3
        j += 4
    while j < ds:
        Bj = B[bo + j * N:bo + (j + 1) * N]
        d0 = np.float32(0.0)
        for i in range(N):
            d0 += t[i] * Bj[i]
        out[o0 + j] = d0
        j += 1


@_njit(fastmath=_REASSOC)
def _mean(W, G, want_grad, M, work):
    """m(W) of one prepared window W (D,) = CompiledMean.numpy; dm/dW into G (D,) if want_grad."""
    (P, PT, fcode, fscale, wlin, scale, offset,
     pnf, pfs, pfl, pfoff, pwoff, pw,
     rnf, rfoff, rfs, rfl, rioff, rinv, rboff, rB, rcoff, rcb, rlogs2, rnoff, raoff, ra,
     mixed, rB32, rbar, rcbc) = M
    F, dF, gF, ubuf, pbuf, gacc, qv, mv, cv, tb, qv32, tb32 = work
    D, ncol = P.shape
    for c in range(ncol):
        z = 0.0
        for d in range(D):
            z += W[d] * PT[c, d]
        s = fscale[c]
        code = fcode[c]
        gF[c] = 0.0
        if code == 0:
            F[c] = z
            dF[c] = 1.0
        elif code == 1:
            F[c] = math.sin(s * z)
            if want_grad:
                dF[c] = s * math.cos(s * z)
        elif code == 2:
            F[c] = math.cos(s * z)
            if want_grad:
                dF[c] = -s * math.sin(s * z)
        elif code == 3:
            F[c] = math.tanh(s * z)
            dF[c] = s * (1.0 - F[c] * F[c])
        elif code == 4:
            F[c] = abs(s * z)
            dF[c] = s * (1.0 if s * z > 0 else (-1.0 if s * z < 0 else 0.0))
        else:
            F[c] = 1.0 if s * z > 0 else (-1.0 if s * z < 0 else 0.0)
            dF[c] = 0.0
    out = 0.0
    for d in range(D):
        out += W[d] * wlin[d]
    # polynomial terms: sum_i w_i prod_j f_j[i_j] over factors j = 0..K-1 (Kronecker order: the
    # last factor fastest).  Value: contract w with the factors from the last one; the stack in
    # ubuf holds U^(K) = w at 0, then U^(K-1), ..., U^(0) = the value (U^(j): w contracted with
    # factors j..K-1).  Gradient of factor j: sum_a p_j[a] U^(j+1)[a d_j + b], p_j = f_0 x .. x f_{j-1}.
    for t in range(pnf.shape[0]):
        K = pnf[t]
        f0 = pfoff[t]
        size = pwoff[t + 1] - pwoff[t]
        w0 = pwoff[t]
        if not want_grad:
            # value only: no stack kept; factors of length 1 are a scalar factor, the first
            # contraction reads the weights in place (0.7 us less per call on the study's PI)
            scal = 1.0
            inw = True
            src = w0
            sz = size
            dst = 0
            for j in range(K - 1, -1, -1):
                dj = pfl[f0 + j]
                sj = pfs[f0 + j]
                if dj == 1:
                    scal *= F[sj]
                    continue
                nsz = sz // dj
                for a in range(nsz):
                    acc = 0.0
                    if inw:
                        for b in range(dj):
                            acc += pw[src + a * dj + b] * F[sj + b]
                    else:
                        for b in range(dj):
                            acc += ubuf[src + a * dj + b] * F[sj + b]
                    ubuf[dst + a] = acc
                inw = False
                src = dst
                dst = 0 if dst > 0 else size   # ping-pong between two halves of the stack
                sz = nsz
            out += scal * (pw[src] if inw else ubuf[src])
            continue
        for i in range(size):
            ubuf[i] = pw[w0 + i]
        uo_j = 0
        sz = size
        for j in range(K - 1, -1, -1):
            dj = pfl[f0 + j]
            sj = pfs[f0 + j]
            nsz = sz // dj
            no = uo_j + sz
            for a in range(nsz):
                acc = 0.0
                for b in range(dj):
                    acc += ubuf[uo_j + a * dj + b] * F[sj + b]
                ubuf[no + a] = acc
            uo_j = no
            sz = nsz
        out += ubuf[uo_j]
        if want_grad:
            pbuf[0] = 1.0                  # p_0 = [1]
            psz = 1
            offs = 0                       # offset and size of U^(1) in the stack
            szs = size
            for j in range(K - 1, 0, -1):
                offs += szs
                szs //= pfl[f0 + j]
            cur_off = offs
            cur_sz = szs
            for j in range(K):
                dj = pfl[f0 + j]
                sj = pfs[f0 + j]
                for b in range(dj):
                    acc = 0.0
                    for a in range(psz):
                        acc += pbuf[a] * ubuf[cur_off + a * dj + b]
                    gF[sj + b] += acc
                if j < K - 1:
                    # p_{j+1} = p_j x f_j in place (from the end), U^(j+2) below U^(j+1)
                    for a in range(psz - 1, -1, -1):
                        pa = pbuf[a]
                        for b in range(dj - 1, -1, -1):
                            pbuf[a * dj + b] = pa * F[sj + b]
                    psz *= dj
                    dn = pfl[f0 + j + 1]
                    nsz = cur_sz * dn
                    cur_off -= nsz
                    cur_sz = nsz
    # RBF terms: sum_i a_i prod_r exp(min(a_r.b_ri + cb_ri - |a_r|^2 / 2, log s2_r)), a_r the
    # factor's features divided by its lengthscales (gacc: a_r, then its gradient sums); loops
    # over the centres are elementwise so that LLVM vectorises them (B stored (d, N)).  mixed:
    # a_r and b_ri centred on the centres' mean (the distance is unchanged, cb recomputed), the
    # products a_r.b_ri and the gradient sums over the centres in float32 (8 lanes, not 4)
    for t in range(rnf.shape[0]):
        N = rnoff[t + 1] - rnoff[t]
        f0 = rfoff[t]
        nf = rnf[t]
        av = ra[raoff[t]:raoff[t] + N]
        for r in range(nf):
            fr = f0 + r
            ds = rfl[fr]
            g0 = 2 * rioff[fr]
            aa = 0.0
            for j in range(ds):
                v = F[rfs[fr] + j] * rinv[rioff[fr] + j]
                if mixed:
                    v -= rbar[rioff[fr] + j]
                gacc[g0 + j] = v
                aa += v * v
            half = 0.5 * aa
            bo = rboff[fr]
            q = qv[r]
            mk = mv[r]
            ls2 = rlogs2[fr]
            if mixed:   # the whole cross kernel in float32 (float64 again for the sums)
                q32 = qv32[r]
                h32 = np.float32(half)
                l32 = np.float32(ls2)
                cbv32 = rcbc[rcoff[fr]:rcoff[fr] + N]
                # four features per pass over the centres (q32 loaded and stored once per four
                # products; the first pass also adds cb - |a|^2 / 2): 4.3 -> 3.4 us for 30 x 2000
                j = 0
                if ds >= 4:
                    a0 = np.float32(gacc[g0])
                    a1 = np.float32(gacc[g0 + 1])
                    a2 = np.float32(gacc[g0 + 2])
                    a3 = np.float32(gacc[g0 + 3])
                    B0 = rB32[bo:bo + N]
                    B1 = rB32[bo + N:bo + 2 * N]
                    B2 = rB32[bo + 2 * N:bo + 3 * N]
                    B3 = rB32[bo + 3 * N:bo + 4 * N]
                    for i in range(N):
                        q32[i] = (cbv32[i] - h32) + ((a0 * B0[i] + a1 * B1[i]) + (a2 * B2[i] + a3 * B3[i]))
                    j = 4
                else:
                    for i in range(N):
                        q32[i] = cbv32[i] - h32
                while j + 4 <= ds:
                    a0 = np.float32(gacc[g0 + j])
                    a1 = np.float32(gacc[g0 + j + 1])
                    a2 = np.float32(gacc[g0 + j + 2])
                    a3 = np.float32(gacc[g0 + j + 3])
                    B0 = rB32[bo + j * N:bo + (j + 1) * N]
                    B1 = rB32[bo + (j + 1) * N:bo + (j + 2) * N]
                    B2 = rB32[bo + (j + 2) * N:bo + (j + 3) * N]
                    B3 = rB32[bo + (j + 3) * N:bo + (j + 4) * N]
                    for i in range(N):
                        q32[i] += (a0 * B0[i] + a1 * B1[i]) + (a2 * B2[i] + a3 * B3[i])
                    j += 4
                while j < ds:
                    aj32 = np.float32(gacc[g0 + j])
                    Bj32 = rB32[bo + j * N:bo + (j + 1) * N]
                    for i in range(N):
                        q32[i] += aj32 * Bj32[i]
                    j += 1
                if want_grad:
                    for i in range(N):
                        qi = q32[i]
                        mk[i] = 1.0 if qi < l32 else 0.0
                        q32[i] = qi if qi < l32 else l32
                else:           # the mask is for the gradient only
                    for i in range(N):
                        qi = q32[i]
                        q32[i] = qi if qi < l32 else l32
                _vexp32(q32, N, tb32)
                if nf > 1:      # one factor reads q32 directly below
                    for i in range(N):
                        q[i] = q32[i]
                continue
            else:
                cbv = rcb[rcoff[fr]:rcoff[fr] + N]
                for i in range(N):
                    q[i] = cbv[i] - half
                for j in range(ds):
                    aj = gacc[g0 + j]
                    Bj = rB[bo + j * N:bo + (j + 1) * N]
                    for i in range(N):
                        q[i] += aj * Bj[i]
            for i in range(N):
                qi = q[i]
                mk[i] = 1.0 if qi < ls2 else 0.0
                q[i] = qi if qi < ls2 else ls2
            _vexp(q, N, tb)
        # c_i = a_i prod_r k_r(x, centre i): one factor needs no product pass
        if nf == 1 and mixed:
            cw32 = qv32[0]
            acc = 0.0
            for i in range(N):
                acc += av[i] * cw32[i]
        elif nf == 1:
            cw = qv[0]
            acc = 0.0
            for i in range(N):
                acc += av[i] * cw[i]
        else:
            for i in range(N):
                cv[i] = av[i]
            for r in range(nf):
                q = qv[r]
                for i in range(N):
                    cv[i] *= q[i]
            acc = 0.0
            for i in range(N):
                acc += cv[i]
        out += acc
        if want_grad:
            for r in range(nf):
                fr = f0 + r
                ds = rfl[fr]
                g0 = 2 * rioff[fr]
                bo = rboff[fr]
                mk = mv[r]
                csum = 0.0
                if nf == 1 and mixed:     # tb32 = a_i k_i (unclamped), straight from q32
                    cw32 = qv32[0]
                    for i in range(N):
                        tv = av[i] * cw32[i] * mk[i]
                        csum += tv
                        # below 1e-30 -> 0: float32 subnormals (a_i k_i of far centres) made the
                        # dot products below ~3x slower (microcode assists); the terms dropped
                        # change the gradient by < 1e-28
                        tb32[i] = tv if abs(tv) > 1e-30 else 0.0
                elif nf == 1:
                    cw = qv[0]
                    for i in range(N):
                        tb[i] = av[i] * cw[i] * mk[i]
                        csum += tb[i]
                else:
                    for i in range(N):
                        tb[i] = cv[i] * mk[i]
                        csum += tb[i]
                if mixed and nf > 1:
                    for i in range(N):
                        tv = tb[i]
                        tb32[i] = tv if abs(tv) > 1e-30 else 0.0
                if mixed:
                    _dots32(tb32, rB32, bo, N, ds, gacc, g0 + ds)
                    for j in range(ds):
                        gF[rfs[fr] + j] += (gacc[g0 + ds + j] - gacc[g0 + j] * csum) * rinv[rioff[fr] + j]
                else:
                    for j in range(ds):
                        Bj = rB[bo + j * N:bo + (j + 1) * N]
                        acc = 0.0
                        for i in range(N):
                            acc += tb[i] * Bj[i]
                        gF[rfs[fr] + j] += (acc - gacc[g0 + j] * csum) * rinv[rioff[fr] + j]
    if want_grad:
        for d in range(D):
            g = wlin[d]
            for c in range(ncol):
                g += P[d, c] * gF[c] * dF[c]
            G[d] = g * scale
    return out * scale + offset


# --------------------------------------------------------------------------- one step


@_njit
def _step(x, u, out, Gz, want_grad, S, M, work):
    """x_{k+1} = A x + B u + offset, theta row + m(prepare(window(x, u))); Gz (n + 1) = the
    gradient of the GP mean in z = (x, u) if want_grad (the wrap shift is piecewise constant)."""
    (state_cols, state_idx, ctrl_cols, per_start, per_stop, Ar, Ac, Av, Bv, off, i_theta, W, Gw) = S
    n = x.shape[0]
    for c in range(state_cols.shape[0]):
        W[state_cols[c]] = x[state_idx[c]]
    for c in range(ctrl_cols.shape[0]):
        W[ctrl_cols[c]] = u
    for p in range(per_start.shape[0]):
        s0 = per_start[p]
        shift = (2.0 * math.pi) * math.floor((W[s0] + math.pi) / (2.0 * math.pi))
        for j in range(s0, per_stop[p]):
            W[j] -= shift
    d = _mean(W, Gw, want_grad, M, work)
    for i in range(n):
        out[i] = off[i] + Bv[i] * u
    for e in range(Ar.shape[0]):
        out[Ar[e]] += Av[e] * x[Ac[e]]
    out[i_theta] += d
    if want_grad:
        for i in range(n + 1):
            Gz[i] = 0.0
        for c in range(state_cols.shape[0]):
            Gz[state_idx[c]] += Gw[state_cols[c]]
        for c in range(ctrl_cols.shape[0]):
            Gz[n] += Gw[ctrl_cols[c]]


@_njit
def _rollout(x0, Ubar, Xbar, kff, Kfb, alphas, lo, hi, feedback, X, Uo, Gz, want_grad, S, M, work, D):
    """Closed-loop rollouts u_k = clamp(U_k + alpha k_k + K_k (x_k - Xbar_k)) for every alpha
    (``ilqg.rollout``); with want_grad (one alpha) also the GP mean's gradients along it.  D: per
    stage k < len(D), added to the step's theta (``set_stage_offsets``)."""
    H = Ubar.shape[0]
    n = x0.shape[0]
    for a in range(alphas.shape[0]):
        for j in range(n):
            X[a, 0, j] = x0[j]
        for k in range(H):
            u = Ubar[k]
            if feedback:
                u += alphas[a] * kff[k]
                for j in range(n):
                    u += Kfb[k, j] * (X[a, k, j] - Xbar[k, j])
            u = min(max(u, lo[k]), hi[k])
            Uo[a, k] = u
            _step(X[a, k], u, X[a, k + 1], Gz[k if want_grad else 0], want_grad, S, M, work)
            if k < D.shape[0]:
                X[a, k + 1, S[10]] += D[k]


@_njit
def _gradients(X, U, Gz, S, M, work, tmp):
    """The GP mean's gradients (H, n + 1) at given points (X[k], U[k])."""
    for k in range(U.shape[0]):
        _step(X[k], U[k], tmp, Gz[k], True, S, M, work)


# --------------------------------------------------------------------------- costs


@_njit
def _costs(X, U, C, r, w, gmax, off, Sw, Qf, xref, out):
    """Running cost sum_k sum_j Sw_kj (0.5 r_j g_j^2 + 0.5 w_j max(|g_j| - g_j^max, 0)^2),
    g_j = c_j'[x_k; u_k] - off_j (``PenaltyCost``: Sw = 1, off = 0; the balance stage terms of
    ``TaskCost``: Sw_kj its stage weights, w_j = 0) + QuadraticTerminalCost, per trajectory (A,)."""
    A, H = X.shape[0], U.shape[1]
    for a in range(A):
        tot = 0.0
        for k in range(H):
            tot = _add_stage_cost(tot, X[a, k], U[a, k], k, C, r, w, gmax, off, Sw)
        out[a] = tot + 0.5 * _terminal_quadratic(X[a, H], Qf, xref)


@_njit
def _add_stage_cost(tot, x, u, k, C, r, w, gmax, off, Sw):
    """tot + stage k's running cost of ``_costs`` at (x, u), its terms added in order."""
    n = x.shape[0]
    for j in range(C.shape[0]):
        s = Sw[k, j]
        if s == 0.0:
            continue
        g = C[j, n] * u - off[j]
        for c in range(n):
            g += C[j, c] * x[c]
        over = abs(g) - gmax[j]
        v = 0.5 * r[j] * g * g
        if over > 0.0:
            v += 0.5 * w[j] * over * over
        tot += s * v
    return tot


@_njit
def _terminal_quadratic(x, Qf, xref):
    """(x - xref)' Qf (x - xref), twice QuadraticTerminalCost."""
    n = x.shape[0]
    term = 0.0
    for i in range(n):
        di = x[i] - xref[i]
        acc = 0.0
        for j in range(n):
            acc += Qf[i, j] * (x[j] - xref[j])
        term += di * acc
    return term


@_njit
def _search(x0, Ubar, Xbar, kff, Kfb, alphas, lo, hi, X, Uo, S, M, work, D, C, r, w, gmax, off, Sw,
            Qf, xref, cutoff, adaptive, out, steps):
    """The line search's candidates (``_rollout`` with gains) with their costs (``_costs``) in one
    pass, each stopped as soon as its running cost so far exceeds ``cutoff`` (out = inf): every
    term is >= 0 (checked by the caller), so such a candidate costs more than the current plan
    and can be neither accepted nor the best.  ``adaptive``: the cutoff falls to the cheapest
    finished candidate; steps (A,): the model steps each candidate took."""
    H = Ubar.shape[0]
    n = x0.shape[0]
    thr = cutoff
    Gz = np.empty((1, n + 1))             # unused (no gradients)
    for a in range(alphas.shape[0]):
        for j in range(n):
            X[a, 0, j] = x0[j]
        tot = 0.0
        pruned = False
        steps[a] = 0
        for k in range(H):
            u = Ubar[k] + alphas[a] * kff[k]
            for j in range(n):
                u += Kfb[k, j] * (X[a, k, j] - Xbar[k, j])
            u = min(max(u, lo[k]), hi[k])
            Uo[a, k] = u
            tot = _add_stage_cost(tot, X[a, k], u, k, C, r, w, gmax, off, Sw)
            if tot > thr:
                pruned = True
                break
            _step(X[a, k], u, X[a, k + 1], Gz[0], False, S, M, work)
            if k < D.shape[0]:
                X[a, k + 1, S[10]] += D[k]
            steps[a] = k + 1
        if pruned:
            out[a] = np.inf
            continue
        out[a] = tot + 0.5 * _terminal_quadratic(X[a, H], Qf, xref)
        if adaptive and out[a] < thr:
            thr = out[a]


# --------------------------------------------------------------------------- backward pass


@_njit
def _backward(X, U, Gz, C, r, w, gmax, off, Sw, Qs, xref, Sr, Sc, Sv, i_theta, lo, hi, mu, state_reg,
              has_extra, Lze, Lzze, kff, Kfb, Vxx, Qzz, VF, lz, Qz, Fu, res):
    """Backward pass of ``ilqg._backward_pass`` for one control (the clamped Newton step),
    F_k = S + e_theta Gz_k' in structured form; running cost as ``_costs`` plus, with ``has_extra``,
    per-stage gradients Lze (H, n+1) and Hessians Lzze (H, n+1, n+1) of another term (the
    risk).  res = (ok, dV1, dV2, n_free)."""
    H, n = U.shape[0], X.shape[1]
    nz = n + 1
    J = C.shape[0]
    Vx = np.empty(n)
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += (X[H, j] - xref[j]) * Qs[j, i]
            Vxx[i, j] = Qs[i, j]
        Vx[i] = acc
    dV1 = 0.0
    dV2 = 0.0
    n_free = 0
    for k in range(H - 1, -1, -1):
        g = Gz[k]
        # running-cost derivatives of the staged penalty terms (C is sparse: skip zeros)
        if has_extra:
            for a in range(nz):
                lz[a] = Lze[k, a]
                for b in range(nz):
                    Qzz[a, b] = Lzze[k, a, b]
        else:
            for a in range(nz):
                lz[a] = 0.0
                for b in range(nz):
                    Qzz[a, b] = 0.0
        for j in range(J):
            s = Sw[k, j]
            if s == 0.0:
                continue
            gj = C[j, n] * U[k] - off[j]
            for c in range(n):
                gj += C[j, c] * X[k, c]
            over = abs(gj) - gmax[j]
            d1 = r[j] * gj
            d2 = r[j]
            if over > 0.0:
                d1 += w[j] * over * (1.0 if gj > 0 else -1.0)
                d2 += w[j]
            d1 *= s
            d2 *= s
            for a in range(nz):
                ca = C[j, a]
                if ca != 0.0:
                    lz[a] += d1 * ca
                    for b in range(nz):
                        if C[j, b] != 0.0:
                            Qzz[a, b] += d2 * ca * C[j, b]
        # Qz = lz + F' Vx,  VF = Vxx F,  Qzz = lzz + F' VF
        vt = Vx[i_theta]
        for a in range(nz):
            Qz[a] = lz[a] + g[a] * vt
        for e in range(Sr.shape[0]):
            Qz[Sc[e]] += Sv[e] * Vx[Sr[e]]
        for i in range(n):
            vi = Vxx[i, i_theta]
            for a in range(nz):
                VF[i, a] = vi * g[a]
        for e in range(Sr.shape[0]):
            ce, re_, ve = Sc[e], Sr[e], Sv[e]
            for i in range(n):
                VF[i, ce] += ve * Vxx[i, re_]
        for a in range(nz):
            ga = g[a]
            if ga != 0.0:
                for b in range(nz):
                    Qzz[a, b] += ga * VF[i_theta, b]
        for e in range(Sr.shape[0]):
            ce, re_, ve = Sc[e], Sr[e], Sv[e]
            for b in range(nz):
                Qzz[ce, b] += ve * VF[re_, b]
        q = Qz[n]
        quu = Qzz[n, n]
        if state_reg:  # V_xx + mu I inside Q_uu and Q_ux (Tassa 2012)
            for i in range(n):
                Fu[i] = 0.0
            Fu[i_theta] = g[n]
            for e in range(Sr.shape[0]):
                if Sc[e] == n:
                    Fu[Sr[e]] += Sv[e]
            fuf = 0.0
            for i in range(n):
                fuf += Fu[i] * Fu[i]
            h = quu + mu * fuf
        else:
            h = quu + mu
        if not h > 0.0:
            res[0] = 0.0
            return
        a_lo, a_hi = lo[k] - U[k], hi[k] - U[k]
        xs = min(max(-q / h, a_lo), a_hi)
        gr = q + h * xs
        kff[k] = xs
        dV1 += xs * q
        dV2 += 0.5 * xs * xs * quu
        clamped = (xs == a_lo and gr > 0.0) or (xs == a_hi and gr < 0.0)
        if clamped:
            for i in range(n):
                Kfb[k, i] = 0.0
                Vx[i] = Qz[i] + Qzz[n, i] * xs
                for j in range(n):
                    Vxx[i, j] = Qzz[i, j]
        else:
            n_free += 1
            for i in range(n):
                quxf = Qzz[n, i]
                if state_reg:
                    extra = Fu[i_theta] * g[i]
                    for e in range(Sr.shape[0]):
                        if Sc[e] == i:
                            extra += Fu[Sr[e]] * Sv[e]
                    quxf += mu * extra
                Kfb[k, i] = -quxf / h
            for i in range(n):
                kv = Kfb[k, i]
                Vx[i] = Qz[i] + kv * (quu * xs + q) + Qzz[n, i] * xs
                for j in range(n):
                    Vxx[i, j] = Qzz[i, j] + kv * (2.0 * Qzz[n, j] + quu * Kfb[k, j])
        for i in range(n):
            for j in range(i + 1, n):
                v = 0.5 * (Vxx[i, j] + Vxx[j, i])
                Vxx[i, j] = v
                Vxx[j, i] = v
    res[0] = 1.0
    res[1] = dV1
    res[2] = dV2
    res[3] = n_free


# --------------------------------------------------------------------------- packing


def _pack_mean(cm, precision: str = "float64") -> tuple:
    """CompiledMean's numpy form as flat arrays for ``_mean`` (ControlError if a part has no
    compiled form: generic kernels, non-linear input maps, polynomial factors on an RBF);
    precision "mixed" adds the centred float32 centres of ``_mean``'s mixed mode."""
    d = cm._np
    if d is None or any(leaf[0] != "cols" for leaf in cm._leaves):
        raise ControlError("the compiled planner needs a GP mean without generic kernel parts "
                           "(CompiledMean.generic > 0); use dfsb.control.ilqg")
    ncol = d["P"].shape[1]
    fcode = np.zeros(ncol, dtype=np.int64)
    fscale = np.ones(ncol)
    for _, sl, fn, sc in cm._leaves:
        fcode[sl] = _FN_CODE[fn]
        fscale[sl] = sc
    pnf, pfs, pfl, pfoff, pwoff, pw = [], [], [], [0], [0], []
    rnf, rfoff, rfs, rfl, rioff, rinv, rboff, rB, rcoff, rcb, rlogs2, rnoff, ra = \
        [], [0], [], [], [0], [], [0], [], [0], [], [], [0], []
    rB32, rbar, rcbc = [], [], []
    for t in d["terms"]:
        if t[0] == "poly":
            fac = [cm._leaves[leaf][1] for leaf, power in t[1] for _ in range(power)]
            pnf.append(len(fac))
            pfs += [sl.start for sl in fac]
            pfl += [sl.stop - sl.start for sl in fac]
            pfoff.append(len(pfs))
            pw.append(np.asarray(t[2], dtype=np.float64).ravel())
            pwoff.append(pwoff[-1] + pw[-1].size)
        else:
            if t[2]:
                raise ControlError("the compiled planner has no RBF x polynomial product terms; "
                                   "use dfsb.control.ilqg")
            rnf.append(len(t[1]))
            a = np.asarray(t[4], dtype=np.float64).ravel()
            for lf, inv_ls, Bt, cb, logs2 in t[1]:
                sl = cm._leaves[lf][1]
                rfs.append(sl.start)
                rfl.append(sl.stop - sl.start)
                rinv.append(np.asarray(inv_ls, dtype=np.float64).ravel())
                rioff.append(rioff[-1] + rfl[-1])
                rB.append(np.ascontiguousarray(np.asarray(Bt, dtype=np.float64)).ravel())   # (d, N)
                rboff.append(rboff[-1] + rB[-1].size)
                rcb.append(np.asarray(cb, dtype=np.float64).ravel())
                rcoff.append(rcoff[-1] + a.size)
                rlogs2.append(float(logs2))
                Bc = np.asarray(Bt, dtype=np.float64)
                bar = Bc.mean(1)
                Bc = Bc - bar[:, None]
                rbar.append(bar)
                rcbc.append((float(logs2) - 0.5 * (Bc * Bc).sum(0)).astype(np.float32))
                rB32.append(np.ascontiguousarray(Bc.astype(np.float32)).ravel())
            rfoff.append(len(rfs))
            ra.append(a)
            rnoff.append(rnoff[-1] + a.size)

    def i(v):
        return np.asarray(v, dtype=np.int64)

    def f(v):
        return np.concatenate(v) if v else np.zeros(0)
    M = (np.ascontiguousarray(d["P"], dtype=np.float64), np.ascontiguousarray(np.asarray(d["P"]).T, dtype=np.float64),
         fcode, fscale,
         np.asarray(d["w_lin"], dtype=np.float64), float(cm.scale), float(cm.offset),
         i(pnf), i(pfs), i(pfl), i(pfoff), i(pwoff), f(pw),
         i(rnf), i(rfoff), i(rfs), i(rfl), i(rioff), f(rinv), i(rboff[:-1]), f(rB), i(rcoff[:-1]),
         f(rcb), np.asarray(rlogs2, dtype=np.float64), i(rnoff), i(rnoff[:-1]), f(ra),
         precision == "mixed", np.concatenate(rB32) if rB32 else np.zeros(0, np.float32),
         f(rbar), np.concatenate(rcbc) if rcbc else np.zeros(0, np.float32))
    max_size = max([pwoff[j + 1] - pwoff[j] for j in range(len(pnf))], default=1)
    stack = 1                       # the suffix-contraction stack: sum_j |U^(j)| (factors of
    for t in range(len(pnf)):       # length 1 do not shrink it)
        sz, tot = pwoff[t + 1] - pwoff[t], pwoff[t + 1] - pwoff[t]
        for length in reversed(pfl[pfoff[t]:pfoff[t + 1]]):
            sz //= length
            tot += sz
        stack = max(stack, tot)
    max_n = max([rnoff[j + 1] - rnoff[j] for j in range(len(rnf))], default=1)
    max_f = max(rnf, default=1)
    work = (np.zeros(ncol), np.zeros(ncol), np.zeros(ncol), np.zeros(stack + 1),
            np.zeros(max_size + 1), np.zeros(2 * max(rioff[-1], 1)), np.zeros((max_f, max_n)),
            np.zeros((max_f, max_n)), np.zeros(max_n), np.zeros(max_n),
            np.zeros((max_f, max_n), np.float32), np.zeros(max_n, np.float32))
    centres = int(rnoff[-1])
    return M, work, centres


def _pack_step(dyn: PlanningDynamics) -> tuple:
    """The step's structure for ``_step``: window columns, periodic blocks, the sparse A, B,
    offset and the theta row, plus the window's scratch arrays."""
    per = [dyn.model.layout[name] for name in dyn.model.config.periodic]
    Ar, Ac = np.nonzero(dyn.A)
    return (np.asarray(dyn._state_cols, dtype=np.int64), np.asarray(dyn._state_idx, dtype=np.int64),
            np.asarray(dyn._ctrl_col, dtype=np.int64),
            np.asarray([sl.start for sl in per], dtype=np.int64),
            np.asarray([sl.stop for sl in per], dtype=np.int64),
            Ar.astype(np.int64), Ac.astype(np.int64), dyn.A[Ar, Ac].copy(),
            dyn.B[:, 0].copy(), dyn.offset.copy(), int(dyn.i_theta),
            np.zeros(dyn.window_dim), np.zeros(dyn.window_dim))


# --------------------------------------------------------------------------- the basin check


@_njit
def _lqr_catch(x0, u_prev, K, xs, steps, rate_step, u_max, box, stay, end_tol, end_speed, dt,
               S, M, work, x, nxt, Gz):
    """``Balance.catches`` on the nonlinear model: x_{j+1} = f(x_j, u_j) under the LQR
    u_j = clamp(-K (x_j - xs)) (rate step from u_{j-1}, then the box) for ``steps`` steps from x0;
    True when theta - xs_theta stays within ``stay``, and ends within ``end_tol`` at a speed
    below ``end_speed`` (box < 1: and |u_j| stays below box x u_max)."""
    n = x0.shape[0]
    it = S[10]
    for j in range(n):
        x[j] = x0[j]
    u = u_prev
    for _ in range(steps):
        v = 0.0
        for j in range(n):
            v -= K[j] * (x[j] - xs[j])
        u = min(max(u + min(max(v - u, -rate_step), rate_step), -u_max), u_max)
        if box < 1.0 and abs(u) >= box * u_max:
            return False
        _step(x, u, nxt, Gz, False, S, M, work)
        for j in range(n):
            x[j] = nxt[j]
        if not abs(x[it] - xs[it]) < stay:      # NaN: not within either
            return False
    e = x[it] - xs[it]
    return abs(e) < end_tol and abs(e - (x[it + 1] - xs[it + 1])) / dt < end_speed


class CompiledCatch:
    """The basin check's simulation on a nonlinear ``PlanningDynamics`` (its GP mean compiled as
    the planner's): ``catches(x, u_prev, K, xs, s, limits)`` is ``_lqr_catch`` from the state x
    (already on xs's upright).  ControlError when the model has no compiled form."""

    def __init__(self, dyn: PlanningDynamics):
        if nb is None:  # pragma: no cover
            raise ControlError("the compiled basin check needs numba (pip install numba)")
        if not isinstance(dyn, PlanningDynamics) or not dyn.fast or dyn.m != 1:
            raise ControlError("the compiled basin check needs a PlanningDynamics(model, arx, fast=True)")
        self.dyn = dyn
        self._M, self._work, _ = _pack_mean(dyn._mean)
        self._S = _pack_step(dyn)
        self._x, self._nxt, self._Gz = np.zeros(dyn.n), np.zeros(dyn.n), np.zeros(dyn.n + 1)

    def catches(self, x, u_prev: float, K, xs, s, limits) -> bool:
        return bool(_lqr_catch(np.ascontiguousarray(x, dtype=np.float64), float(u_prev),
                               np.ascontiguousarray(K, dtype=np.float64).reshape(-1),
                               np.ascontiguousarray(xs, dtype=np.float64), int(s.basin_steps),
                               limits.rate_max * limits.dt, float(limits.u_max), float(s.basin_box),
                               float(s.basin_stay), float(s.basin_end), float(s.basin_end_speed),
                               float(limits.dt), self._S, self._M, self._work, self._x, self._nxt,
                               self._Gz))


# --------------------------------------------------------------------------- the planner


def _staged_terms(running):
    """(C, r, w, gmax, off, stage weights (H, J) or None = 1 everywhere, risk) of a running cost:
    a ``PenaltyCost``, or a ``TaskCost``-like one (``pen`` its PenaltyCost; stage-weighted
    quadratic terms 0.5 sum_j w_kj r_j (c_j'[x; u] - off_j)^2 from ``C``, ``r``, ``off``, ``w``
    (H,) or (H, J); ``risk`` * log(1 + ``var``(x, u)) per stage when ``risk`` > 0)."""
    if isinstance(running, PenaltyCost):
        return (running.C, running.r, running.w, running.gmax, np.zeros(len(running.r)), None, None)
    pen = getattr(running, "pen", None)
    if not isinstance(pen, PenaltyCost) or not all(hasattr(running, a) for a in ("C", "r", "off", "w")):
        return None
    Jb = len(running.r)
    C = np.concatenate([pen.C, np.asarray(running.C, dtype=np.float64)])
    r = np.concatenate([pen.r, np.asarray(running.r, dtype=np.float64)])
    w = np.concatenate([pen.w, np.zeros(Jb)])
    gmax = np.concatenate([pen.gmax, np.full(Jb, np.inf)])
    off = np.concatenate([np.zeros(len(pen.r)), np.asarray(running.off, dtype=np.float64)])
    wk = np.asarray(running.w, dtype=np.float64)
    if wk.ndim < 2:        # one stage weight for every row
        wk = np.repeat(wk.reshape(-1, 1), Jb, 1)
    Sw = np.concatenate([np.ones((wk.shape[0], len(pen.r))), wk], 1)
    risk = float(getattr(running, "risk", 0.0) or 0.0)
    var = getattr(running, "var", None) if risk > 0 else None
    if risk > 0 and var is None:
        return None
    return C, r, w, gmax, off, Sw, (risk, var) if risk > 0 else None


class CompiledPlanner:
    """iLQG on ``PlanningDynamics`` with a ``PenaltyCost`` (or ``TaskCost``: penalty + balance
    stage terms + GP-variance risk) and a ``QuadraticTerminalCost``, every per-step operation
    compiled (module docstring; the risk's variance and its gradient in torch, batched over the
    horizon).  ``plan`` is ``ilqg`` (the same iterations, regularisation schedule, line search
    and stopping tests; results equal to rounding, a test); ``rollout``, ``jacobians`` and
    ``costs`` are its parts.  u_min, u_max: scalars or (H,).  ``precision="mixed"``: the RBF
    cross kernel's products with the centres in float32 (centred; exponent, sums and everything
    else float64): ~2x faster GP means, means within ~1e-6 of float64 (a test).  The numba kernels
    compile on first use (cached on disk afterwards)."""

    def __init__(self, dyn: PlanningDynamics, running, terminal: QuadraticTerminalCost,
                 precision: str = "float64"):
        if nb is None:  # pragma: no cover
            raise ControlError("the compiled planner needs numba (pip install numba)")
        if not isinstance(dyn, PlanningDynamics) or not dyn.fast or dyn.m != 1:
            raise ControlError("the compiled planner needs a PlanningDynamics(model, arx, fast=True)")
        if precision not in ("float64", "mixed"):
            raise ControlError(f"precision must be 'float64' or 'mixed', not {precision!r}")
        self.dyn = dyn
        self.n = n = dyn.n
        self.precision = precision
        self._M, self._work, self.centres = _pack_mean(dyn._mean, precision)
        self._S = _pack_step(dyn)
        self._theta_offset0 = float(self._S[9][dyn.i_theta])
        self._D = np.zeros(0)                                  # per-stage theta offsets (none)
        SAB = np.concatenate([dyn.A, dyn.B], 1)               # S = [A B], (n, n + 1)
        Sr, Sc = np.nonzero(SAB)
        self._Sjac = (Sr.astype(np.int64), Sc.astype(np.int64), SAB[Sr, Sc].copy())
        self._bw = (np.zeros((n, n)), np.zeros((n + 1, n + 1)), np.zeros((n, n + 1)), np.zeros(n + 1),
                    np.zeros(n + 1), np.zeros(n), np.zeros(4))
        self._no_extra = (np.zeros((1, n + 1)), np.zeros((1, n + 1, n + 1)))
        self.set_costs(running, terminal)

    def set_theta_offset(self, d: float) -> None:
        """Every compiled step (rollouts, plans) adds ``d`` to Delta theta from now on (0: the
        model's own step; ``MPCSettings.disturbance_gain``).  The gradients do not change."""
        self._S[9][self.dyn.i_theta] = self._theta_offset0 + float(d)

    def set_stage_offsets(self, D) -> None:
        """Stage k (< len(D)) of every rollout and plan from now on adds D[k] to its step's
        Delta theta (``MPCSettings.grey_guide``); an empty D: none.  The gradients do not change."""
        self._D = np.ascontiguousarray(D, dtype=np.float64).reshape(-1)

    def set_costs(self, running, terminal: QuadraticTerminalCost) -> None:
        """Swap the costs (e.g. another target, or the replan's ``TaskCost``), keeping the
        compiled dynamics."""
        terms = _staged_terms(running)
        if terms is None or not isinstance(terminal, QuadraticTerminalCost):
            raise ControlError("the compiled planner needs a PenaltyCost (or a TaskCost) and a "
                               "QuadraticTerminalCost")
        C, r, w, gmax, off, Sw, risk = terms
        if C.shape[1] != self.n + 1 or terminal.Qf.shape != (self.n, self.n):
            raise ControlError("the costs' dimensions do not match the planning dynamics")
        self._C = (np.ascontiguousarray(C), r.copy(), w.copy(), gmax.copy(), off.copy())
        self._Sw = None if Sw is None else np.ascontiguousarray(Sw)
        self._risk = risk
        Qf = np.ascontiguousarray(terminal.Qf)
        self._T = (Qf, 0.5 * (Qf + Qf.T), terminal.x_ref.copy())
        # every cost term >= 0: a line-search candidate may stop once it costs more than the plan
        self._prunable = bool((r >= 0).all() and (w >= 0).all() and (Sw is None or (Sw >= 0).all())
                              and np.linalg.eigvalsh(self._T[1]).min() >= 0.0)

    def _stage_weights(self, H: int) -> np.ndarray:
        if self._Sw is None:
            return np.ones((H, self._C[0].shape[0]))
        if self._Sw.shape[0] < H:
            raise ControlError(f"the running cost has stage weights for {self._Sw.shape[0]} steps, "
                               f"the plan {H}")
        return self._Sw[:H]

    # ---------------------------------------------------------------- parts
    def _box(self, b, H):
        return np.ascontiguousarray(np.broadcast_to(np.asarray(b, dtype=np.float64).reshape(-1), (H,)))

    def rollout(self, x0, U, Xbar=None, k=None, K=None, alphas=(1.0,), u_min=-np.inf, u_max=np.inf,
                gradients: bool = False):
        """X (A, H+1, n), U (A, H) of clamp(U + alpha k + K (x - Xbar)) for every alpha (without
        gains: clamp(U)); with ``gradients`` (one alpha) also Gz (H, n + 1), the GP mean's
        gradient in (x, u) along it (the theta row of [f_x f_u] minus the constant part)."""
        x0 = np.ascontiguousarray(x0, dtype=np.float64).reshape(-1)
        U = np.ascontiguousarray(U, dtype=np.float64).reshape(-1)
        H, n = U.shape[0], self.n
        alphas = np.ascontiguousarray(alphas, dtype=np.float64).reshape(-1)
        feedback = K is not None
        if not feedback:
            Xbar, k, K = np.zeros((1, n)), np.zeros(1), np.zeros((1, n))
        X = np.empty((alphas.size, H + 1, n))
        Uo = np.empty((alphas.size, H))
        Gz = np.empty((H if gradients else 1, n + 1))
        _rollout(x0, U, np.ascontiguousarray(Xbar, dtype=np.float64),
                 np.ascontiguousarray(k, dtype=np.float64).reshape(-1), np.ascontiguousarray(K, dtype=np.float64).reshape(-1, n),
                 alphas, self._box(u_min, H), self._box(u_max, H), feedback, X, Uo, Gz, gradients,
                 self._S, self._M, self._work, self._D)
        return (X, Uo, Gz) if gradients else (X, Uo)

    def simulate(self, x0, G) -> np.ndarray:
        """Open-loop rollouts X (B, H+1, n) of set-point sequences G (B, H) from x0 (n,)
        (``PlanningDynamics.simulate`` compiled; no clamping)."""
        G = np.atleast_2d(np.asarray(G, dtype=np.float64))
        return np.stack([self.rollout(x0, g)[0][0] for g in G])

    def gradients(self, X, U) -> np.ndarray:
        """Gz (H, n + 1): the GP mean's gradient at the points (X[k], U[k])."""
        X = np.ascontiguousarray(X, dtype=np.float64)
        U = np.ascontiguousarray(U, dtype=np.float64).reshape(-1)
        Gz = np.empty((U.shape[0], self.n + 1))
        _gradients(X, U, Gz, self._S, self._M, self._work, np.empty(self.n))
        return Gz

    def jacobians(self, X, U):
        """(f_x (H, n, n), f_u (H, n, 1)) at (X[k], U[k]), dense (for checks; ``plan`` keeps
        them structured)."""
        Gz = self.gradients(X, U)
        H, n = Gz.shape[0], self.n
        fx = np.repeat(self.dyn.A[None], H, axis=0)
        fu = np.repeat(self.dyn.B[None], H, axis=0)
        fx[:, self.dyn.i_theta, :] += Gz[:, :n]
        fu[:, self.dyn.i_theta, 0] += Gz[:, n]
        return fx, fu

    def costs(self, X, U) -> np.ndarray:
        """Total cost (A,) of X (A, H+1, n), U (A, H)."""
        X = np.ascontiguousarray(X, dtype=np.float64)
        U = np.ascontiguousarray(U, dtype=np.float64)
        if X.ndim == 2:
            X, U = X[None], U.reshape(1, -1)
        A, H = U.shape
        out = np.empty(A)
        _costs(X, U, *self._C, self._stage_weights(H), self._T[0], self._T[2], out)
        if self._risk is not None:
            risk, var = self._risk
            out += risk_terms(var, risk, X[:, :H].reshape(A * H, self.n), U.reshape(-1)).reshape(A, H).sum(1)
        return out

    def search(self, x0, U, X, k, K, alphas, u_min, u_max, cutoff: float = np.inf):
        """Line-search candidates (X (A, H+1, n), U (A, H), costs (A,)) of
        ``rollout(x0, U, X, k, K, alphas, ...)`` and ``costs``; with a finite ``cutoff`` (and
        every cost term >= 0) a candidate whose running cost passes it (or, without a risk term,
        passes the cheapest finished candidate) is stopped there: cost inf, its states unset;
        cutoff inf: every candidate in full.
        ``self.search_steps`` (A,): the model steps each candidate took (H if not stopped)."""
        U = np.ascontiguousarray(U, dtype=np.float64).reshape(-1)
        H, n = U.shape[0], self.n
        alphas = np.ascontiguousarray(alphas, dtype=np.float64).reshape(-1)
        if not self._prunable:
            cutoff = np.inf
        Xc = np.empty((alphas.size, H + 1, n))
        Uc = np.empty((alphas.size, H))
        out = np.empty(alphas.size)
        self.search_steps = np.zeros(alphas.size, dtype=np.int64)
        _search(np.ascontiguousarray(x0, dtype=np.float64).reshape(-1), U, np.ascontiguousarray(X),
                np.ascontiguousarray(k, dtype=np.float64).reshape(-1),
                np.ascontiguousarray(K, dtype=np.float64).reshape(-1, n), alphas,
                self._box(u_min, H), self._box(u_max, H), Xc, Uc, self._S, self._M, self._work, self._D,
                *self._C, self._stage_weights(H), self._T[0], self._T[2], float(cutoff),
                self._risk is None and bool(np.isfinite(cutoff)), out, self.search_steps)
        if self._risk is not None:
            risk, var = self._risk
            ok = np.isfinite(out)
            if ok.any():
                A = int(ok.sum())
                out[ok] += risk_terms(var, risk, Xc[ok, :H].reshape(A * H, n),
                                      Uc[ok].reshape(-1)).reshape(A, H).sum(1)
        return Xc, Uc, out

    def risk_derivatives(self, X, U):
        """(gz (H, n+1), Gauss-Newton Hessian (H, n+1, n+1)) of the risk term at (X[k], U[k]), or
        None without one."""
        if self._risk is None:
            return None
        risk, var = self._risk
        _, gz, gzz = risk_terms(var, risk, X, U, derivatives=True)
        return np.ascontiguousarray(gz), np.ascontiguousarray(gzz)

    def backward(self, X, U, Gz, u_min, u_max, mu: float, reg: str = "control", extra=None):
        """(k (H,), K (H, n), dV (2,), n_free) or None when Q_uu + regularisation is not
        positive (``ilqg._backward_pass``).  ``extra``: ``risk_derivatives`` along (X, U)."""
        H = U.shape[0]
        kff, Kfb = np.zeros(H), np.zeros((H, self.n))
        bw = self._bw
        if extra is None and self._risk is not None:
            extra = self.risk_derivatives(X[:-1], U)
        ex = self._no_extra if extra is None else extra
        _backward(np.ascontiguousarray(X), np.ascontiguousarray(U).reshape(-1), Gz, *self._C,
                  self._stage_weights(H), self._T[1], self._T[2], *self._Sjac, self.dyn.i_theta,
                  self._box(u_min, H), self._box(u_max, H), float(mu), reg == "state",
                  extra is not None, ex[0], ex[1], kff, Kfb, *bw)
        res = bw[-1]
        if res[0] == 0.0:
            return None
        return kff, Kfb, res[1:3].copy(), int(res[3])

    # ---------------------------------------------------------------- iLQG
    def plan(self, x0, U0, u_min, u_max, *, max_iter: int = 100, tol: float = 1e-6,
             mu_init: float = 1.0, alphas=10.0 ** -np.linspace(0, 3, 11), tol_grad: float = 1e-4,
             mu_min: float = 1e-6, mu_max: float = 1e10, mu_factor: float = 1.6,
             z_min: float = 0.0, reg: str = "control", line_search: str = "batched",
             prune: bool = True, stop_at: float | None = None, clock=time.thread_time,
             min_iter: int = 1) -> ILQGResult:
        """``ilqg(dyn, running, terminal, x0, U0, u_min, u_max, dynamics_jac=dyn.jacobians, ...)``
        compiled: same arguments and result (x0 (n,); U0 (H,) or (H, 1)).  A warm-started MPC
        replan is ``plan(x_measured, shifted_plan, ..., max_iter=1, mu_init=1e-6, alphas=...)``;
        ``line_search="backtracking"`` rolls the step sizes out one at a time and takes the
        first acceptable one (``ilqg``'s option).  ``prune``: line-search candidates stop once
        they cost more than the current plan (``search``): the same plan, accepted or not, as
        without; only a rejected step's reported alpha and ratio can differ.

        Anytime iterations (``stop_at``, a time on ``clock``, default thread CPU time): after
        ``min_iter`` iterations, the next one starts only when ``clock() + t_next <= stop_at``,
        t_next the longest iteration so far (the first counted from the call, its initial
        rollout with the Jacobians standing in for the next one's); ``max_iter`` still caps them.
        The result is the plan of the iterations run, identical to ``max_iter`` = that number
        (``message`` says "time budget reached")."""
        if reg not in ("control", "state"):
            raise ControlError(f"reg must be 'control' or 'state', not {reg!r}")
        if line_search not in ("batched", "backtracking"):
            raise ControlError(f"line_search must be 'batched' or 'backtracking', not {line_search!r}")
        x0 = np.asarray(x0, dtype=np.float64).reshape(-1)
        U0 = np.asarray(U0, dtype=np.float64).reshape(-1)
        H = U0.shape[0]
        lo, hi = self._box(u_min, H), self._box(u_max, H)
        if np.any(lo > hi) or np.isnan(lo).any() or np.isnan(hi).any():
            raise ControlError("u_min must be <= u_max everywhere")
        self._stage_weights(H)
        alphas = np.asarray(alphas, dtype=np.float64).reshape(-1)
        t_call = clock() if stop_at is not None else 0.0
        t_longest = 0.0
        t0 = time.perf_counter()
        Xa, Ua, Gz = self.rollout(x0, np.clip(U0, lo, hi), u_min=lo, u_max=hi, gradients=True)
        X, U = Xa[0], Ua[0]
        cost = float(self.costs(Xa, Ua)[0])
        if not (np.isfinite(cost) and np.isfinite(X).all()):
            raise ControlError("the initial rollout of U0 is not finite")
        extra = self.risk_derivatives(X[:-1], U)
        t_init = time.perf_counter() - t0
        mu, dmu = float(mu_init), 1.0
        k_ff = K_fb = None
        history: list[dict] = []
        converged, message = False, "maximum iterations reached"
        it = 0
        for it in range(1, max_iter + 1):
            if stop_at is not None and it > 1:
                now = clock()
                t_longest = max(t_longest, now - t_call)
                if it > min_iter and now + t_longest > stop_at:
                    it -= 1
                    message = "time budget reached"
                    break
                t_call = now
            timing = {"dynamics_s": 0.0, "jacobians_s": 0.0, "backward_s": 0.0, "forward_s": 0.0}
            if it == 1:
                timing["initial_rollout_s"] = t_init   # includes the fused Jacobians
            if Gz is None:
                t0 = time.perf_counter()
                Gz = self.gradients(X[:-1], U)
                extra = self.risk_derivatives(X[:-1], U)
                timing["jacobians_s"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            while True:
                bp = self.backward(X, U, Gz, lo, hi, mu, reg, extra)
                if bp is not None:
                    break
                dmu = max(dmu * mu_factor, mu_factor)
                mu = max(mu * dmu, mu_min)
                if mu > mu_max:
                    break
            timing["backward_s"] = time.perf_counter() - t0
            entry = {"iteration": it, "cost": cost, "mu": mu, "alpha": None, "expected": 0.0,
                     "actual": 0.0, "ratio": None, "accepted": False, "g_norm": None, "time": timing}
            if bp is None:
                history.append(entry)
                message = "mu exceeded mu_max in the backward pass"
                break
            k_ff, K_fb, dV, n_free = bp
            g_norm = float(np.mean(np.abs(k_ff) / (np.abs(U) + 1.0)))
            entry["g_norm"] = g_norm
            if g_norm < tol_grad and (mu < 1e-5 or n_free == 0):
                dmu = min(dmu / mu_factor, 1.0 / mu_factor)
                mu = mu * dmu * (mu > mu_min)
                history.append(entry)
                converged, message = True, "gradient norm below tol_grad"
                break
            t0 = time.perf_counter()
            cutoff = cost if (prune and z_min >= 0.0) else np.inf
            if line_search == "batched":
                Xc, Uc, costs = self.search(x0, U, X, k_ff, K_fb, alphas, lo, hi, cutoff)
                accepted, w, dcost, alpha, expected, z = line_search_pick(
                    cost, costs, Xc, alphas, dV, z_min)
                timing["rollouts"] = len(alphas)
                timing["rollout_steps"] = int(self.search_steps.sum())
            else:   # one step size at a time, the first acceptable one (Tassa's serial search)
                best = None
                tried = steps_run = 0
                for a in alphas:
                    tried += 1
                    Xa, Ua, ca = self.search(x0, U, X, k_ff, K_fb, [a], lo, hi, cutoff)
                    steps_run += int(self.search_steps[0])
                    pick = line_search_pick(cost, ca, Xa, np.array([a]), dV, z_min)
                    if best is None or pick[2] > best[0][2]:
                        best = (pick, Xa, Ua, ca)
                    if pick[0]:
                        break
                (accepted, w, dcost, alpha, expected, z), Xc, Uc, costs = best
                timing["rollouts"] = tried
                timing["rollout_steps"] = steps_run
            timing["dynamics_s"] = time.perf_counter() - t0   # rollouts and costs, fused
            entry.update(alpha=alpha, expected=float(expected), actual=dcost, ratio=float(z),
                         accepted=accepted, mu=mu)
            if accepted:
                X, U, old_cost, cost = Xc[w], Uc[w], cost, float(costs[w])
                entry["cost"] = cost
                Gz = None
                dmu = min(dmu / mu_factor, 1.0 / mu_factor)
                mu = mu * dmu * (mu > mu_min)
            else:
                dmu = max(dmu * mu_factor, mu_factor)
                mu = max(mu * dmu, mu_min)
            history.append(entry)
            if accepted and dcost < tol * abs(old_cost):
                converged, message = True, "relative cost change below tol"
                break
            if not accepted and mu > mu_max:
                message = "mu exceeded mu_max in the line search"
                break
        return ILQGResult(X=X, U=U[:, None].copy(), cost=cost, iterations=it, converged=converged,
                          history=history, message=message, k=None if k_ff is None else k_ff[:, None],
                          K=None if K_fb is None else K_fb[:, None, :])

