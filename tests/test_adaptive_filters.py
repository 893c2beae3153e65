"""LMS, NLMS, RLS (eq. 20 of Shahsavari 2014) and inverse QR-RLS weight updates."""

import json

import numpy as np
import pytest

from hil.algorithms.adaptive_filters import InverseQrRls, Lms, Nlms, Rls
from hil.core import ParameterError


def _problem(n=12, samples=600, noise=0.1, seed=0):
    rng = np.random.default_rng(seed)
    w0 = rng.standard_normal(n)
    x = rng.standard_normal((samples, n))
    return w0, x, x @ w0 + noise * rng.standard_normal(samples)


def _run(filt, x, d):
    for xi, di in zip(x, d, strict=True):
        filt.update(xi, di - filt.weights @ xi)
    return filt


def test_inverse_qr_rls_equals_rls():
    # the two propagate the same P (eq. 20) by different arithmetic: equal weights to rounding
    _, x, d = _problem()
    a = _run(Rls(12, 0.98, 10.0), x, d)
    b = _run(InverseQrRls(12, 0.98, 10.0), x, d)
    assert np.max(np.abs(a.weights - b.weights)) < 1e-8
    assert np.max(np.abs(a.p - b.p)) < 1e-8 * np.max(np.abs(a.p))
    assert np.allclose(np.triu(b.sqrt_p, 1), 0.0)  # the Cholesky factor stays lower triangular


def test_rls_is_weighted_least_squares():
    # independent computation: RLS with P0 = delta I minimises sum g^(k-j) e_j^2 + g^k |w|^2 / delta
    _, x, d = _problem(n=6, samples=200)
    g, delta = 0.99, 5.0
    f = _run(Rls(6, g, delta), x, d)
    w = g ** np.arange(len(d) - 1, -1, -1)
    lhs = (x.T * w) @ x + g ** len(d) / delta * np.eye(6)
    assert np.allclose(f.weights, np.linalg.solve(lhs, (x.T * w) @ d), atol=1e-9)


@pytest.mark.parametrize("cls", [Rls, InverseQrRls])
def test_block_rls_is_sequential(cls):
    # a 2-D block with errors formed from the weights at the block start gives sample-by-sample RLS
    _, x, d = _problem(n=8, samples=240)
    seq = _run(cls(8, 0.995, 10.0), x, d)
    blk = cls(8, 0.995, 10.0)
    for i in range(0, 240, 24):
        blk.update(x[i:i + 24], d[i:i + 24] - x[i:i + 24] @ blk.weights)
    assert np.max(np.abs(seq.weights - blk.weights)) < 1e-10


def test_lms_and_nlms_updates():
    x, e = np.array([1.0, -2.0, 0.5]), 0.3
    assert np.allclose(Lms(3, 0.1).update(x, e), 0.1 * e * x)
    assert np.allclose(Nlms(3, 0.5, eps=1e-3).update(x, e), 0.5 * e * x / (1e-3 + x @ x))
    xb, eb = np.vstack([x, 2 * x]), np.array([0.3, -0.1])
    assert np.allclose(Lms(3, 0.1).update(xb, eb), 0.1 * (0.3 * x - 0.2 * x))  # block: summed
    assert np.allclose(Lms(3, 0.1).update(x, e, step_size=0.2), 0.2 * e * x)


@pytest.mark.parametrize("make", [lambda: Lms(12, 0.02), lambda: Nlms(12, 0.3)])
def test_lms_family_converges(make):
    # noiseless white regressor: the weights converge to the true ones (mean-square stable steps)
    w0, x, d = _problem(samples=3000, noise=0.0)
    assert np.max(np.abs(_run(make(), x, d).weights - w0)) < 1e-6


@pytest.mark.parametrize("make", [lambda: Rls(4, 0.9), lambda: InverseQrRls(4, 0.9), lambda: Nlms(4, 0.1)])
def test_state_round_trip(make):
    _, x, d = _problem(n=4, samples=50)
    a = _run(make(), x, d)
    b = make()
    b.set_state(json.loads(json.dumps(a.state())))
    assert np.array_equal(a.update(x[0], 0.2), b.update(x[0], 0.2))


@pytest.mark.parametrize("make, field", [
    (lambda: Lms(3, 0.0), "step_size"), (lambda: Lms(3, -1.0), "step_size"), (lambda: Lms(0, 0.1), "n"),
    (lambda: Nlms(3, 0.5, eps=0.0), "eps"), (lambda: Rls(3, 0.0), "forgetting"),
    (lambda: Rls(3, 1.01), "forgetting"), (lambda: InverseQrRls(3, 0.9, delta=-1.0), "delta"),
])
def test_validation(make, field):
    with pytest.raises(ParameterError) as err:
        make()
    assert err.value.field == field


def test_compiled_inverse_qr_rls_equals_the_numpy_reference():
    """The numba row loop against the numpy reference: blocks of 1-8 rows, a step scale, after a restore."""
    rng = np.random.default_rng(7)
    n = 65
    ref, fast = (InverseQrRls(n, 0.9999, 10.0, core=c) for c in ("numpy", "compiled"))
    for k in range(300):
        rows = int(rng.integers(1, 9))
        x, e = rng.standard_normal((rows, n)), rng.standard_normal(rows)
        scale = 0.7 if k % 3 else 1.0
        np.testing.assert_allclose(fast.update(x, e, scale), ref.update(x, e, scale), rtol=1e-9, atol=1e-12)
        if k == 150:  # a restored state goes on identically
            fast = InverseQrRls(n, 0.9999, 10.0, core="compiled")
            fast.set_state(ref.state())
    np.testing.assert_allclose(fast.sqrt_p, ref.sqrt_p, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(fast.weights, ref.weights, rtol=1e-9, atol=1e-12)
    with pytest.raises(ParameterError, match="core"):
        InverseQrRls(n, core="fortran")


@pytest.mark.parametrize("core", ["numpy", "compiled"])
def test_inverse_qr_rls_state_is_a_copy_and_must_be_lower_triangular(core):
    """A restored P^(1/2) is the filter's own (updating the source leaves it alone), and only a lower-triangular
    factor of the filter's size is taken: the compiled rows skip the entries above the diagonal."""
    source, target = InverseQrRls(4, core=core), InverseQrRls(4, core=core)
    target.set_state(source.state())
    target.sqrt_p = source.sqrt_p
    source.update(np.ones(4), 1.0)
    np.testing.assert_array_equal(target.sqrt_p, 10.0 * np.eye(4))  # delta = 100: P^(1/2) = 10 I, untouched
    assert not np.array_equal(source.sqrt_p, target.sqrt_p)
    with pytest.raises(ParameterError, match="above the diagonal"):
        target.sqrt_p = np.ones((4, 4))
    with pytest.raises(ParameterError, match="above the diagonal"):  # a diverged state is refused, not loaded
        target.set_state({"weights": [0.0] * 4, "sqrt_p": np.full((4, 4), np.nan).tolist()})
    with pytest.raises(ParameterError, match="shape"):
        target.sqrt_p = np.eye(3)
