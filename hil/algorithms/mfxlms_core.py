"""The compiled per-sample core of MFX-LMS (:class:`hil.algorithms.mfxlms.MfxLmsCompensator`, ``core="compiled"``).

One call of :func:`run_span` does what the numpy reference does per
sub-block (``_step`` and ``_emit``) for every sub-block of a span of PES up to
the next revolution end: the auxiliary error (10), ``V_h`` and the step-size
law, the weight update (6) and the injection (5) ``L`` samples ahead with its
noise-shaped rounding. The revolution's end (guard, identification, staged
activation) stays in Python, once per revolution.

Layout. No ``N x 2h`` table is read per sample: at 190 harmonics the three
tables (1.2 MB each) sat in L3 and cost more than the arithmetic. A sub-block's
regressor ``P`` (``b x 2h``: ``sin, cos(w_i n T)``) is made from two
``N``-sample base tables (:func:`phi_block`), and every product of the update
is one of ``P`` with a vector mapped per harmonic (:data:`COEF_ROWS`): the
filtered regressor is ``psi(n) = T phi(n)`` ((8)-(9): ``T`` the 2x2 block of
``alpha_i Re/Im R_bar_i``), and the regressor ``L`` samples later is ``phi(n)``
rotated by ``w_i L``, so ``psi(n) . v = phi(n) . T^T v``,
``sum_n psi(n) e_n = T sum_n phi(n) e_n`` and ``phi(n + L) . v = phi(n) . Rot^T v``.
``P W`` (``W`` a few columns) is a dot product of each row of ``P`` with each column, summed in SIMD
lanes (:func:`_times`: 1.7x BLAS's dgemm at this shape), ``P^T e`` row-by-row ``axpy``
(OpenBLAS threads its gemv at this size); the results equal the reference's to rounding.

Emitted blocks (the reference's ``_Segment`` deque) are a ring: ``starts``,
``lengths`` per slot, ``thetas`` chained (slot ``j`` holds the ``theta`` a
block ramps from, slot ``j + 1`` the one it ramps to), ``ptr = [head, count]``,
and the values indexed by sample modulo ``values.size``.
"""

from __future__ import annotations

import numba
import numpy as np

#: longest block of one MFX-LMS update (samples); also the identifier's and the filters' block
MAX_BLOCK = 40

# indices of the float state vector of run_span (the compensator's state array, which its attributes read and write)
V_SUM, V_COUNT, REV_ACC, ACC_N, V_H, MU, ADAPTING, CLIPPED, SHAPING = range(9)  # SHAPING: 4 values
# indices of the parameter vector of run_span
MU_UB, RHO, V_D, STEP_SCALE, STEP_BOUND, LSB, LIMIT = range(7)
#: rows of the per-harmonic coefficient array (``mfxlms.harmonic_coefficients``): ``z alpha Re R``,
#: ``z alpha Im R``, ``alpha Re R`` (the map ``T`` of psi, ``z`` 0 for the sine at Nyquist), ``z alpha``,
#: ``alpha`` (of phi), ``cos w L`` and ``sin w L`` (the rotation by the look-ahead)
COEF_ROWS = PS_S, PS_X, PS_C, PH_S, PH_C, COS_L, SIN_L = range(7)


@numba.njit(cache=True)
def sub_block_length(k: int, k0: int, remaining: int, update_block: int, sectors: int) -> int:
    """Length of the sub-block from sample ``k``: on the grid of ``update_block`` from ``k0`` (engaging),
    ending at revolution ends, at most ``remaining``; so the result does not depend on the calls."""
    return min(remaining, update_block - (k - k0) % update_block, sectors - k % sectors)


@numba.njit(cache=True)
def variable_step_size(v_h: float, adapting: bool, mu_ub: float, rho: float,
                       v_d: float, settled: bool = True) -> tuple[float, bool]:
    """Our step-size law with hysteresis (docs/mfxlms.md): returns ``(mu, adapting)``.

    Adapting: ``mu = min(mu_ub, rho (v_h - v_d))``, freezing when ``v_h <= v_d``;
    frozen: restart when ``v_h > V_ub = mu_ub/rho + v_d``. Until ``settled`` (the ``V_h`` window full)
    the estimate is too young to freeze on: an adapting law steps at ``max(0, mu)`` and stays adapting (a
    first sub-block's ``V_h`` below ``v_d`` froze it for good on a drive whose RRO was within ``V_ub``).
    """
    if adapting and not settled:
        return max(0.0, min(mu_ub, rho * (v_h - v_d))), True
    if adapting and v_h <= v_d or not adapting and v_h <= mu_ub / rho + v_d:
        return 0.0, False
    return min(mu_ub, rho * (v_h - v_d)), True


@numba.njit(cache=True)
def phi_block(start: int, n: int, harmonics: np.ndarray, sin_base: np.ndarray, cos_base: np.ndarray) -> np.ndarray:
    """``P[t]`` = ``[sin(w_i (start + t) T) ..., cos(...) ...]`` (``n x 2h``, eq. 4 with alpha = 1).

    The first row from the base tables ``sin, cos(2 pi m / N)`` at ``m = (k_i start) mod N``, the next
    by the rotation through ``w_i`` (drift a few ulp over a block; a gather per value cost 2.3 ns).
    """
    big_n, h = sin_base.size, harmonics.size
    p = np.empty((n, 2 * h))
    if n == 0:
        return p
    rot_s, rot_c, sin, cos = np.empty(h), np.empty(h), np.empty(h), np.empty(h)
    for i in range(h):
        idx = (harmonics[i] * (start % big_n)) % big_n
        sin[i], cos[i] = sin_base[idx], cos_base[idx]
        rot_s[i], rot_c[i] = sin_base[harmonics[i] % big_n], cos_base[harmonics[i] % big_n]
    p[0, :h], p[0, h:] = sin, cos
    for t in range(1, n):
        for i in range(h):
            s, c = sin[i], cos[i]
            sin[i], cos[i] = s * rot_c[i] + c * rot_s[i], c * rot_c[i] - s * rot_s[i]
        p[t, :h], p[t, h:] = sin, cos
    return p


@numba.njit(cache=True, fastmath={"reassoc", "contract"})  # reassociated sums only: equal to rounding
def _times(p: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``P W^T`` for ``W`` of a few rows: each row of ``P`` dotted with each of ``W``'s (contiguous both)."""
    out = np.empty((p.shape[0], w.shape[0]))
    for t in range(p.shape[0]):
        row = p[t]
        for c in range(w.shape[0]):
            col = w[c]
            acc = 0.0
            for i in range(row.size):
                acc += row[i] * col[i]
            out[t, c] = acc
    return out


@numba.njit(cache=True)
def _psi_map(coef: np.ndarray, v: np.ndarray, out: np.ndarray) -> None:
    """``out = T^T v``: ``psi(n) . v = phi(n) . out`` (8)-(9)."""
    h = coef.shape[1]
    for i in range(h):
        vs, vc = v[i], v[h + i]
        out[i] = coef[PS_S, i] * vs - coef[PS_X, i] * vc
        out[h + i] = coef[PS_X, i] * vs + coef[PS_C, i] * vc


@numba.njit(cache=True)
def _phi_map(coef: np.ndarray, v: np.ndarray, rotate: bool, out: np.ndarray) -> None:
    """``out``: ``phi(n + d) . v = phi(n) . out`` with ``phi = alpha basis``, ``d`` = L if ``rotate`` else 0."""
    h = coef.shape[1]
    for i in range(h):
        vs, vc = coef[PH_S, i] * v[i], coef[PH_C, i] * v[h + i]
        if rotate:
            cd, sd = coef[COS_L, i], coef[SIN_L, i]
            out[i], out[h + i] = cd * vs - sd * vc, sd * vs + cd * vc
        else:
            out[i], out[h + i] = vs, vc


@numba.njit(cache=True)
def _block_filter(obs: np.ndarray, toeplitz: np.ndarray, powers: np.ndarray, ctrb: np.ndarray,
                  x: np.ndarray, u: np.ndarray, y: np.ndarray) -> None:
    """``dsp.BlockStateSpace.step``: ``y = O x + T u``, ``x <- A^n x + K_n u`` (x in place)."""
    n, nx, width = u.size, x.size, ctrb.shape[1]
    for i in range(n):
        acc = 0.0
        for m in range(nx):
            acc += obs[i, m] * x[m]
        for m in range(i + 1):
            acc += toeplitz[i, m] * u[m]
        y[i] = acc
    x_new = np.zeros(nx)
    for r in range(nx):
        acc = 0.0
        for m in range(nx):
            acc += powers[n, r, m] * x[m]
        for m in range(n):
            acc += ctrb[r, width - n + m] * u[m]
        x_new[r] = acc
    x[:] = x_new


@numba.njit(cache=True)
def emit(start: int, n: int, p: np.ndarray, coef: np.ndarray, rotate: bool, theta: np.ndarray,
         theta_emitted: np.ndarray, probe: np.ndarray, params: np.ndarray, shaping_on: bool, state: np.ndarray,
         starts: np.ndarray, lengths: np.ndarray, thetas: np.ndarray, values: np.ndarray, ptr: np.ndarray,
         out: np.ndarray) -> None:
    """The injection of samples ``[start, start + n)`` into ``out`` (the reference's ``_emit``).

    ``p`` is :func:`phi_block` of ``[start - d, start - d + n)``, ``d`` = L if ``rotate`` else 0.
    ``theta`` moves linearly from ``theta_emitted`` to ``theta`` over the block (5),
    plus ``probe``, rounded by second-order error feedback (``dsp.noise_shaped_quantise``,
    its state in ``state[SHAPING:]``), clipped (counted in ``state[CLIPPED]``);
    the block is appended to the ring and ``theta_emitted`` set to ``theta``.
    """
    w = np.empty((2, theta.size))  # the columns of W, as rows
    _phi_map(coef, theta_emitted, rotate, w[0])
    _phi_map(coef, theta - theta_emitted, rotate, w[1])
    both = _times(p, w)
    for i in range(n):
        out[i] = both[i, 0] + (i + 1) / n * both[i, 1] + probe[i]  # eq. (5), L samples ahead, interpolated
    if shaping_on and n:
        lsb = params[LSB]
        s1, s2, r1, r2 = state[SHAPING], state[SHAPING + 1], state[SHAPING + 2], state[SHAPING + 3]
        c1 = c2 = cs1 = cs2 = 0.0
        for i in range(n):  # q = (1 - q^-1)^2 round(S), S the double cumulative sum of u / lsb
            cs1 += out[i] / lsb
            c1 = s1 + cs1
            cs2 += c1
            c2 = s2 + cs2
            r = np.rint(c2)
            out[i] = (r - 2.0 * r1 + r2) * lsb
            r2, r1 = r1, r
        state[SHAPING], state[SHAPING + 1], state[SHAPING + 2], state[SHAPING + 3] = c1, c2 - r1, 0.0, r2 - r1
    limit = params[LIMIT]
    for i in range(n):
        if abs(out[i]) > limit:
            state[CLIPPED] += 1.0
            out[i] = min(max(out[i], -limit), limit)
    if n:
        slots = starts.size
        if ptr[1] == slots - 1:  # full (only after gaps in the samples): the oldest block is stale
            ptr[0], ptr[1] = (ptr[0] + 1) % slots, ptr[1] - 1
        j = (ptr[0] + ptr[1]) % slots
        thetas[j] = theta_emitted
        thetas[(j + 1) % slots] = theta
        starts[j], lengths[j] = start, n
        for i in range(n):
            values[(start + i) % values.size] = out[i]
        ptr[1] += 1
    theta_emitted[:] = theta


@numba.njit(cache=True)
def run_span(k: int, k0: int, e: np.ndarray, lookahead: int, update_block: int, harmonics: np.ndarray,
             sin_base: np.ndarray, cos_base: np.ndarray, coef: np.ndarray, mask: np.ndarray, norm: np.ndarray,
             theta: np.ndarray, theta_emitted: np.ndarray, starts: np.ndarray, lengths: np.ndarray,
             thetas: np.ndarray, values: np.ndarray, ptr: np.ndarray, exact: bool, obs: np.ndarray,
             toeplitz: np.ndarray, powers: np.ndarray, ctrb: np.ndarray, x: np.ndarray, v_buf: np.ndarray,
             e_rev: np.ndarray, acc_u: np.ndarray, state: np.ndarray, params: np.ndarray, frozen: bool,
             any_active: bool, variable: bool, shaping_on: bool, probe: np.ndarray, aux: np.ndarray,
             out: np.ndarray, u_dac_out: np.ndarray) -> int:
    """Sub-blocks of ``e`` (PES from sample ``k``) up to its end or the next revolution end.

    Per sub-block, as the reference's ``_step`` then ``_emit``: ``R_bar[u_A]`` of
    the blocks applied (quasi-static ``psi^T theta_used``, or the exact filter of
    the applied values when ``exact``), the auxiliary error (10) into ``aux``,
    ``V_h`` and the step-size law, the update (6) ``theta += mu (mask psi)^T (ebar / norm)``
    (``norm`` 1, or NLMS's ``eps + |reg_k|^2``) unless ``frozen``, and the
    injection of the samples ``L`` ahead into ``out``. The applied values go to
    ``u_dac_out`` (for the identifier). Returns the number of samples consumed.
    """
    n2 = theta.size
    h = n2 // 2
    sectors = sin_base.size
    slots = starts.size
    i = 0
    while i < e.size:
        b = sub_block_length(k, k0, e.size - i, update_block, sectors)
        s = k % sectors
        p = phi_block(k, b, harmonics, sin_base, cos_base)
        ebar = aux[i:i + b]
        u_dac = u_dac_out[i:i + b]
        ebar[:] = e[i:i + b]
        u_dac[:] = 0.0
        # columns of psi's products: per block applied here psi^T (theta0 - theta) and psi^T (theta1 - theta0),
        # and psi^T (-theta) (last) where no block was applied or the filter is exact
        used = 0  # the blocks that start before this sub-block ends (in order)
        while used < ptr[1] and starts[(ptr[0] + used) % slots] < k + b:
            used += 1
        last = 0 if exact else 2 * used  # the column of psi^T (-theta)
        w = np.zeros((last + 1, n2))  # the columns of W, as rows
        lo_of, hi_of = np.zeros(used, dtype=np.int64), np.zeros(used, dtype=np.int64)
        covered = np.zeros(b, dtype=np.bool_)
        for q in range(used):
            j = (ptr[0] + q) % slots
            lo, hi = max(starts[j], k), min(starts[j] + lengths[j], k + b)
            lo_of[q], hi_of[q] = lo, hi
            if lo < hi:
                theta0, step = thetas[j], thetas[(j + 1) % slots] - thetas[j]
                ramp_sum = 0.0
                for t in range(lo, hi):
                    ramp_sum += (t - starts[j] + 1) / lengths[j]
                    u_dac[t - k] = values[t % values.size]
                    covered[t - k] = True
                if not exact:
                    _psi_map(coef, theta0 - theta, w[2 * q])
                    _psi_map(coef, step, w[2 * q + 1])
                for c in range(n2):
                    acc_u[c] += theta0[c] * (hi - lo) + step[c] * ramp_sum
        _psi_map(coef, -theta, w[last])
        r = _times(p, w)
        if exact:  # ebar = e + R_bar[u_A] - psi^T theta, R_bar[u_A] the exact response to what was applied
            r_u = np.zeros(b)
            _block_filter(obs, toeplitz, powers, ctrb, x, u_dac, r_u)
            for t in range(b):
                ebar[t] += r_u[t] + r[t, last]
        else:  # quasi-static: ebar = e + psi^T (theta_used - theta), eq. (10)
            for q in range(used):
                j = (ptr[0] + q) % slots
                for t in range(lo_of[q], hi_of[q]):
                    ramp = (t - starts[j] + 1) / lengths[j]
                    ebar[t - k] += r[t - k, 2 * q] + ramp * r[t - k, 2 * q + 1]
            for t in range(b):
                if not covered[t]:  # no block applied here: theta_used = 0
                    ebar[t] += r[t, last]
        while ptr[1] > 0 and starts[ptr[0]] + lengths[ptr[0]] <= k + b:
            ptr[0], ptr[1] = (ptr[0] + 1) % slots, ptr[1] - 1
        e_rev[s:s + b] = e[i:i + b]
        state[ACC_N] += b
        wv = k % v_buf.size  # sub-blocks end at revolution boundaries, so within the window
        power = 0.0
        old = 0.0
        for t in range(b):
            power += ebar[t] * ebar[t]
            old += v_buf[wv + t]
            v_buf[wv + t] = ebar[t] * ebar[t]
        state[REV_ACC] += power
        state[V_SUM] += power - old
        state[V_COUNT] = min(state[V_COUNT] + b, float(v_buf.size))
        state[V_H] = max(state[V_SUM], 0.0) / state[V_COUNT]
        if not frozen:
            if variable:
                mu, adapting = variable_step_size(state[V_H], state[ADAPTING] != 0.0, params[MU_UB], params[RHO],
                                                  params[V_D], state[V_COUNT] >= v_buf.size)
                state[MU], state[ADAPTING] = mu, 1.0 if adapting else 0.0
            else:
                state[MU] = params[MU_UB]
            if state[MU] > 0 and any_active:
                mu = state[MU]
                if mu * params[STEP_SCALE] >= params[STEP_BOUND]:  # the bound moved with G_hat
                    mu = 0.5 * params[STEP_BOUND] / params[STEP_SCALE]
                sums = np.zeros(n2)  # sum_n phi(n) err_n; psi's is T of it
                for t in range(b):
                    err, row = ebar[t] / norm[s + t], p[t]
                    for c in range(n2):
                        sums[c] += row[c] * err
                for c in range(h):
                    ss, sc = sums[c], sums[h + c]
                    theta[c] += mu * (mask[c] * (coef[PS_S, c] * ss + coef[PS_X, c] * sc))  # eq. (6)
                    theta[h + c] += mu * (mask[h + c] * (coef[PS_C, c] * sc - coef[PS_X, c] * ss))
        emit(k + lookahead, b, p, coef, True, theta, theta_emitted, probe[i:i + b], params, shaping_on, state,
             starts, lengths, thetas, values, ptr, out[i:i + b])
        k += b
        i += b
        if k % sectors == 0:
            break
    return i
