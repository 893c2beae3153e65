"""The compiled per-sample core of MFX-LMS (:class:`hil.algorithms.mfxlms.MfxLmsCompensator`, ``core="compiled"``).

One call of :func:`run_span` does what the numpy reference does per
sub-block (``_step`` and ``_emit``) for every sub-block of a span of PES up to
the next revolution end: the auxiliary error (10), ``V_h`` and the step-size
law, the weight update (6) and the injection (5) ``L`` samples ahead with its
noise-shaped rounding. The revolution's end (guard, identification, staged
activation) stays in Python, once per revolution.

Layout. The products over the ``2h`` columns run as column-by-column ``axpy``
over the samples of a sub-block (``psi_t``, ``phi_t`` are the tables
transposed, ``2h x N``), and the update as row-by-row ``axpy`` over the
columns (``reg``, ``N x 2h``): independent lanes the compiler vectorises
without ``fastmath``, so the summation order is fixed and the results equal the
reference's to rounding.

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

# indices of the float state vector of run_span (packed from and into the compensator's attributes)
V_SUM, V_COUNT, REV_ACC, ACC_N, V_H, MU, ADAPTING, CLIPPED, SHAPING = range(9)  # SHAPING: 4 values
# indices of the parameter vector of run_span
MU_UB, RHO, V_D, STEP_SCALE, STEP_BOUND, LSB, LIMIT = range(7)


@numba.njit(cache=True)
def sub_block_length(k: int, k0: int, remaining: int, update_block: int, sectors: int) -> int:
    """Length of the sub-block from sample ``k``: on the grid of ``update_block`` from ``k0`` (engaging),
    ending at revolution ends, at most ``remaining``; so the result does not depend on the calls."""
    return min(remaining, update_block - (k - k0) % update_block, sectors - k % sectors)


@numba.njit(cache=True)
def variable_step_size(v_h: float, adapting: bool, mu_ub: float, rho: float,
                       v_d: float) -> tuple[float, bool]:
    """Our step-size law with hysteresis (docs/mfxlms.md): returns ``(mu, adapting)``.

    Adapting: ``mu = min(mu_ub, rho (v_h - v_d))``, freezing when ``v_h <= v_d``;
    frozen: restart when ``v_h > V_ub = mu_ub/rho + v_d``.
    """
    if adapting and v_h <= v_d or not adapting and v_h <= mu_ub / rho + v_d:
        return 0.0, False
    return min(mu_ub, rho * (v_h - v_d)), True


@numba.njit(cache=True)
def _add_matvec(table_t: np.ndarray, col: int, x: np.ndarray, y: np.ndarray, out_x: np.ndarray,
                out_y: np.ndarray, lo: int, hi: int) -> None:
    """``out_x[lo:hi] += A.T @ x`` and ``out_y[lo:hi] += A.T @ y`` (none if ``y`` is empty),
    ``A = table_t[:, col + lo:col + hi]``: one pass over the table, column by column into local accumulators."""
    n = hi - lo
    acc_x, acc_y = np.zeros(n), np.zeros(n)
    if y.size:
        for j in range(x.size):
            xj, yj = x[j], y[j]
            row = table_t[j, col + lo:col + hi]
            for i in range(n):
                acc_x[i] += row[i] * xj
                acc_y[i] += row[i] * yj
        out_y[lo:hi] += acc_y
    else:
        for j in range(x.size):
            xj = x[j]
            row = table_t[j, col + lo:col + hi]
            for i in range(n):
                acc_x[i] += row[i] * xj
    out_x[lo:hi] += acc_x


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
def emit(start: int, n: int, sectors: int, phi_t: np.ndarray, theta: np.ndarray, theta_emitted: np.ndarray,
         probe: np.ndarray, params: np.ndarray, shaping_on: bool, state: np.ndarray, starts: np.ndarray,
         lengths: np.ndarray, thetas: np.ndarray, values: np.ndarray, ptr: np.ndarray, out: np.ndarray) -> None:
    """The injection of samples ``[start, start + n)`` into ``out`` (the reference's ``_emit``).

    ``theta`` moves linearly from ``theta_emitted`` to ``theta`` over the block (5),
    plus ``probe``, rounded by second-order error feedback (``dsp.noise_shaped_quantise``,
    its state in ``state[SHAPING:]``), clipped (counted in ``state[CLIPPED]``);
    the block is appended to the ring and ``theta_emitted`` set to ``theta``.
    """
    base = np.zeros(n)
    slope = np.zeros(n)
    dtheta = theta - theta_emitted
    i0 = 0
    while i0 < n:  # contiguous runs of the table (a block may wrap the revolution)
        col = (start + i0) % sectors
        m = min(n - i0, sectors - col)
        _add_matvec(phi_t, col - i0, theta_emitted, dtheta, base, slope, i0, i0 + m)
        i0 += m
    for i in range(n):
        out[i] = base[i] + (i + 1) / n * slope[i] + probe[i]  # eq. (5), L samples ahead, interpolated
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
def run_span(k: int, k0: int, e: np.ndarray, lookahead: int, sectors: int, update_block: int,
             psi_t: np.ndarray, reg: np.ndarray, norm: np.ndarray, phi_t: np.ndarray, theta: np.ndarray,
             theta_emitted: np.ndarray, starts: np.ndarray, lengths: np.ndarray, thetas: np.ndarray,
             values: np.ndarray, ptr: np.ndarray, exact: bool, obs: np.ndarray, toeplitz: np.ndarray,
             powers: np.ndarray, ctrb: np.ndarray, x: np.ndarray, v_buf: np.ndarray, e_rev: np.ndarray,
             acc_u: np.ndarray, state: np.ndarray, params: np.ndarray, frozen: bool, any_active: bool,
             variable: bool, shaping_on: bool, probe: np.ndarray, aux: np.ndarray, out: np.ndarray,
             u_dac_out: np.ndarray) -> int:
    """Sub-blocks of ``e`` (PES from sample ``k``) up to its end or the next revolution end.

    Per sub-block, as the reference's ``_step`` then ``_emit``: ``R_bar[u_A]`` of
    the blocks applied (quasi-static ``psi^T theta_used``, or the exact filter of
    the applied values when ``exact``), the auxiliary error (10) into ``aux``,
    ``V_h`` and the step-size law, the update (6) ``theta += mu reg^T (ebar / norm)``
    (``norm`` 1, or NLMS's ``eps + |reg_k|^2``) unless ``frozen``, and the
    injection of the samples ``L`` ahead into ``out``. The applied values go to
    ``u_dac_out`` (for the identifier). Returns the number of samples consumed.
    """
    n2 = theta.size
    slots = starts.size
    i = 0
    while i < e.size:
        b = sub_block_length(k, k0, e.size - i, update_block, sectors)
        s = k % sectors
        ebar = aux[i:i + b]
        u_dac = u_dac_out[i:i + b]
        ebar[:] = e[i:i + b]
        u_dac[:] = 0.0
        r_d = np.zeros(b)  # psi^T (theta0 - theta) per sample
        r_s = np.zeros(b)  # psi^T (theta1 - theta0) per sample
        ramp = np.zeros(b)
        covered = np.zeros(b, dtype=np.bool_)
        for q in range(ptr[1]):
            j = (ptr[0] + q) % slots
            if starts[j] >= k + b:
                break
            lo, hi = max(starts[j], k), min(starts[j] + lengths[j], k + b)
            if lo < hi:
                theta0, step = thetas[j], thetas[(j + 1) % slots] - thetas[j]
                ramp_sum = 0.0
                for t in range(lo, hi):
                    ramp[t - k] = (t - starts[j] + 1) / lengths[j]
                    ramp_sum += ramp[t - k]
                    u_dac[t - k] = values[t % values.size]
                    covered[t - k] = True
                if not exact:
                    _add_matvec(psi_t, s, theta0 - theta, step, r_d, r_s, lo - k, hi - k)
                for c in range(n2):
                    acc_u[c] += theta0[c] * (hi - lo) + step[c] * ramp_sum
        while ptr[1] > 0 and starts[ptr[0]] + lengths[ptr[0]] <= k + b:
            ptr[0], ptr[1] = (ptr[0] + 1) % slots, ptr[1] - 1
        if exact:  # ebar = e + R_bar[u_A] - psi^T theta, R_bar[u_A] the exact response to what was applied
            r_u = np.zeros(b)
            _block_filter(obs, toeplitz, powers, ctrb, x, u_dac, r_u)
            _add_matvec(psi_t, s, -theta, theta[:0], r_d, r_s, 0, b)
            for t in range(b):
                ebar[t] += r_u[t] + r_d[t]
        else:  # quasi-static: ebar = e + psi^T (theta_used - theta), eq. (10)
            for t in range(b):
                if not covered[t]:  # no block applied here: theta_used = 0
                    for c in range(n2):
                        r_d[t] -= psi_t[c, s + t] * theta[c]
                ebar[t] += r_d[t] + ramp[t] * r_s[t]
        e_rev[s:s + b] = e[i:i + b]
        state[ACC_N] += b
        w = k % v_buf.size  # sub-blocks end at revolution boundaries, so within the window
        power = 0.0
        old = 0.0
        for t in range(b):
            power += ebar[t] * ebar[t]
            old += v_buf[w + t]
            v_buf[w + t] = ebar[t] * ebar[t]
        state[REV_ACC] += power
        state[V_SUM] += power - old
        state[V_COUNT] = min(state[V_COUNT] + b, float(v_buf.size))
        state[V_H] = max(state[V_SUM], 0.0) / state[V_COUNT]
        if not frozen:
            if variable:
                mu, adapting = variable_step_size(state[V_H], state[ADAPTING] != 0.0, params[MU_UB], params[RHO],
                                                  params[V_D])
                state[MU], state[ADAPTING] = mu, 1.0 if adapting else 0.0
            else:
                state[MU] = params[MU_UB]
            if state[MU] > 0 and any_active:
                mu = state[MU]
                if mu * params[STEP_SCALE] >= params[STEP_BOUND]:  # the bound moved with G_hat
                    mu = 0.5 * params[STEP_BOUND] / params[STEP_SCALE]
                dw = np.zeros(n2)
                for t in range(b):
                    err = ebar[t] / norm[s + t]
                    row = reg[s + t]
                    for c in range(n2):
                        dw[c] += row[c] * err
                for c in range(n2):
                    theta[c] += mu * dw[c]  # eq. (6)
        emit(k + lookahead, b, sectors, phi_t, theta, theta_emitted, probe[i:i + b], params, shaping_on, state,
             starts, lengths, thetas, values, ptr, out[i:i + b])
        k += b
        i += b
        if k % sectors == 0:
            break
    return i
