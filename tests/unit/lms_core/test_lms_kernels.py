"""lms_core kernels against plain numpy references (hypothesis), eq. 11–12 sample by sample,
and the LMS stability bound 2/(N·Px) on an open-loop identification toy."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from lms_core import kernels as K
from lms_core.offline import FxLMS, PaperLMS, SyncCanceller

finite = st.floats(-10.0, 10.0, allow_nan=False, allow_infinity=False)


def numpy_paper_lms(x, p, taps, mu, leak=0.0, normalise=False, eps=1e-6, clamp=0.0):
    """Eq. 11–12 written out literally with numpy (the reference implementation)."""
    w = np.zeros(taps)
    y = np.zeros(len(x))
    e = np.zeros(len(x))
    wh = np.zeros((len(x), taps))
    for n in range(len(x)):
        xv = np.array([x[n - i] if n - i >= 0 else 0.0 for i in range(taps)])  # x(n-i)
        wh[n] = w
        y[n] = np.sum(w * xv)                                                  # eq. 11
        if clamp > 0:
            y[n] = np.clip(y[n], -clamp, clamp)
        e[n] = p[n] + y[n]                                                     # Fig. 8
        m = mu / (eps + xv @ xv) if normalise else mu
        w = (1.0 - leak) * w - m * e[n] * xv                                   # eq. 12
    return y, e, wh, w


@settings(max_examples=60, deadline=None)
@given(taps=st.integers(1, 24), n=st.integers(1, 120), mu=st.floats(0.0, 0.2),
       leak=st.sampled_from([0.0, 1e-3, 0.1]), normalise=st.booleans(),
       clamp=st.sampled_from([0.0, 0.5, 5.0]), seed=st.integers(0, 2**31 - 1))
def test_paper_lms_equals_eq_11_12(taps, n, mu, leak, normalise, clamp, seed):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=n)
    p = rng.normal(size=n)
    y0, e0, wh0, w0 = numpy_paper_lms(x, p, taps, mu, leak, normalise, 1e-6, clamp)
    res = PaperLMS(taps, mu, leak=leak, normalise=normalise, clamp=clamp or None).run(x, p)
    # the kernels' dot products may be reassociated (fastmath "reassoc"), numpy's are summed in
    # another order; over 120 adaptive steps that leaves a few ulp-level 1e-12 differences
    # (hypothesis found 2.0e-12 on 0.59), any algorithmic difference is O(1)
    tol = dict(rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(res.y, y0, **tol)
    np.testing.assert_allclose(res.e, e0, **tol)
    np.testing.assert_allclose(res.w, wh0, **tol)
    np.testing.assert_allclose(res.w_final, w0, **tol)


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 32), vals=st.lists(finite, min_size=1, max_size=80), seed=st.integers(0, 2**31 - 1))
def test_push_window_matches_history(n, vals, seed):
    buf = np.zeros(2 * n)
    pos = 0
    hist = []
    for v in vals:
        pos = K.push(buf, 0, pos, n, v)
        hist.insert(0, v)
        want = np.array((hist + [0.0] * n)[:n])
        np.testing.assert_array_equal(buf[pos:pos + n], want)
    w = np.random.default_rng(seed).normal(size=n)
    want = np.array((hist + [0.0] * n)[:n])
    assert K.fir_output(w, 0, buf, pos, n) == pytest.approx(float(w @ want), rel=1e-12, abs=1e-12)
    assert K.window_power(buf, pos, n) == pytest.approx(float(want @ want), rel=1e-12, abs=1e-12)
    w2 = w.copy()
    wn2 = K.lms_update(w2, 0, buf, pos, n, 0.3, 0.99)
    np.testing.assert_allclose(w2, 0.99 * w - 0.3 * want, rtol=1e-12, atol=1e-12)
    assert wn2 == pytest.approx(float(w2 @ w2), rel=1e-12)


@settings(max_examples=100, deadline=None)
@given(wr=finite, wi=finite, e=finite, th=st.floats(0, 2 * math.pi), gr=finite, gi=finite,
       mu=st.floats(0, 1), keep=st.floats(0.5, 1), normalise=st.booleans())
def test_sync_kernels_match_complex_numpy(wr, wi, e, th, gr, gi, mu, keep, normalise):
    W = complex(wr, wi)
    c, s = math.cos(th), math.sin(th)
    assert K.sync_output(wr, wi, c, s) == pytest.approx((W * np.exp(1j * th)).real, abs=1e-9)
    G = complex(gr, gi)
    hr, hi = K.phase_correction(gr, gi, normalise)
    if abs(G) ** 2 > 1e-30:
        H = 1 / G if normalise else np.conj(G)
        assert complex(hr, hi) == pytest.approx(H, rel=1e-9, abs=1e-12)
    else:
        assert (hr, hi) == (0.0, 0.0)
    nr, ni = K.sync_update(wr, wi, e, c, s, hr, hi, mu, keep)
    want = keep * W - mu * complex(hr, hi) * 2 * e * np.exp(-1j * th)
    assert complex(nr, ni) == pytest.approx(want, rel=1e-9, abs=1e-9)


@settings(max_examples=100, deadline=None)
@given(gr=st.floats(-5, 5), gi=st.floats(-5, 5), f=st.floats(1.0, 990.0))
def test_two_tap_filter_realises_the_complex_gain(gr, gi, f):
    wt = 2 * math.pi * f / 2000.0
    q = K.quarter_period_delay(wt, 63)
    a, b = K.two_tap_from_gain(gr, gi, wt, q)
    if abs(math.sin(q * wt)) >= 1e-6:
        h = a + b * np.exp(-1j * wt * q)
        assert h == pytest.approx(complex(gr, gi), abs=1e-9)


@settings(max_examples=100, deadline=None)
@given(target=st.one_of(finite, st.just(math.nan), st.just(math.inf)), prev=finite,
       gain=st.floats(0, 1), clamp=st.floats(0.01, 10), slew=st.floats(1e-4, 5))
def test_output_stage_matches_reference(target, prev, gain, clamp, slew):
    o = K.output_stage(target, prev, gain, clamp, slew)
    t = 0.0 if math.isnan(target) else gain * float(np.clip(target, -clamp, clamp))
    want = float(np.clip(prev + np.clip(t - prev, -slew, slew), -clamp, clamp))
    assert math.isfinite(o)
    assert o == pytest.approx(want, abs=1e-12)
    assert abs(o) <= clamp


def test_fade_gain_ramps_both_ways():
    g = 0.0
    for _ in range(10):
        g = K.fade_gain(g, True, 0.25)
    assert g == 1.0
    g = K.fade_gain(g, False, 0.25)
    assert g == 0.75


def numpy_fxlms(x, p, taps, mu, hm, ht):
    w = np.zeros(taps)
    xs = np.concatenate([np.zeros(64), x])
    xf_all = np.convolve(x, hm)[:len(x)]
    xf = np.concatenate([np.zeros(taps), xf_all])
    ys = np.zeros(len(x) + 64)
    e = np.zeros(len(x))
    for n in range(len(x)):
        xv = xs[64 + n - np.arange(taps)]
        ys[64 + n] = w @ xv
        e[n] = p[n] + sum(ht[j] * ys[64 + n - j] for j in range(len(ht)))
        w = w - mu * e[n] * xf[taps + n - np.arange(taps)]
    return ys[64:], e, w


@settings(max_examples=30, deadline=None)
@given(taps=st.integers(1, 12), n=st.integers(1, 80), mu=st.floats(0, 0.1), seed=st.integers(0, 2**31 - 1))
def test_fxlms_matches_numpy(taps, n, mu, seed):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=n)
    p = rng.normal(size=n)
    hm = rng.normal(size=rng.integers(1, 5))
    ht = rng.normal(size=rng.integers(1, 5))
    y0, e0, w0 = numpy_fxlms(x, p, taps, mu, hm, ht)
    res = FxLMS(taps, mu, path_model=hm, true_path=ht).run(x, p)
    np.testing.assert_allclose(res.y, y0, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(res.e, e0, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(res.w_final, w0, rtol=1e-10, atol=1e-10)


@settings(max_examples=30, deadline=None)
@given(n=st.integers(1, 80), mu=st.floats(0, 0.1), seed=st.integers(0, 2**31 - 1),
       harm=st.sampled_from([(1,), (1, 2), (1, 3, 5)]))
def test_sync_canceller_matches_numpy(n, mu, seed, harm):
    rng = np.random.default_rng(seed)
    th = rng.uniform(0, 2 * np.pi, n)
    p = rng.normal(size=n)
    g = rng.normal(size=len(harm)) + 1j * rng.normal(size=len(harm))
    res = SyncCanceller(harm, mu, path_gain=g).run(th, p)
    W = np.zeros(len(harm), complex)
    for k in range(n):
        z = np.exp(1j * np.array(harm) * th[k])
        y = float(np.sum((W * z).real))
        e = p[k] + y
        assert res.y[k] == pytest.approx(y, rel=1e-9, abs=1e-9)
        assert res.e[k] == pytest.approx(e, rel=1e-9, abs=1e-9)
        W = W - mu * (1 / g) * 2 * e * np.conj(z)
    np.testing.assert_allclose(res.w_final[0::2] + 1j * res.w_final[1::2], W, rtol=1e-9, atol=1e-9)


def test_offline_api_validates_and_has_no_hidden_state():
    f = PaperLMS(4, 0.01)
    x = np.sin(np.arange(50))
    r1 = f.run(x, np.cos(np.arange(50)))
    r2 = f.run(x, np.cos(np.arange(50)))
    np.testing.assert_array_equal(r1.w_final, r2.w_final)
    y, e, w = r1
    assert w.shape == (50, 4)
    with pytest.raises(ValueError, match="primary has length 3"):
        f.run(x, np.zeros(3))
    bad = x.copy()
    bad[7] = np.nan
    with pytest.raises(ValueError, match=r"reference\[7\]"):
        f.run(bad, x)
    with pytest.raises(ValueError, match="mu"):
        PaperLMS(4, -1.0)
    with pytest.raises(ValueError, match="taps"):
        PaperLMS(0, 0.1)
    with pytest.raises(ValueError, match="harmonics"):
        SyncCanceller((0,))


@pytest.mark.parametrize("factor, converges", [(0.3, True), (3.0, False)])
def test_stability_bound_open_loop_identification(factor, converges):
    """Identify an unknown FIR with white noise: converges below 2/(N·Px), diverges above."""
    rng = np.random.default_rng(3)
    n_taps = 16
    px = 0.7
    x = rng.normal(scale=math.sqrt(px), size=6000)
    h = rng.normal(size=n_taps)
    p = -np.convolve(x, h)[:x.size]          # e = p + y -> y must learn +h
    mu = factor * 2.0 / (n_taps * px)
    with np.errstate(all="ignore"):
        res = PaperLMS(n_taps, mu).run(x, p)
    e_start = np.sqrt(np.mean(p[:200] ** 2))
    e_end = np.sqrt(np.mean(res.e[-500:] ** 2))
    if converges:
        assert e_end < 1e-3 * e_start
        np.testing.assert_allclose(res.w_final, h, atol=1e-3)
    else:
        assert not (e_end < e_start)          # grows (or overflows to inf/nan)


# --- the validating public wrappers (kernels.py: private jitted kernel + checked wrapper) ---------

PUBLIC = ("push", "fir_output", "window_power", "lms_update", "lms_step", "two_tap_from_gain",
          "quarter_period_delay", "sync_output", "sync_update", "phase_correction", "clamp",
          "output_stage", "fade_gain")


@pytest.mark.parametrize("name", PUBLIC)
def test_each_public_kernel_is_a_checked_wrapper_of_a_private_jitted_one(name):
    import os
    pub = getattr(K, name)
    priv = getattr(K, "_" + name)
    assert not hasattr(pub, "py_func"), f"kernels.{name} is jitted: the public name must check first"
    if os.environ.get("NUMBA_DISABLE_JIT") != "1":
        assert hasattr(priv, "py_func"), f"kernels._{name} is not jitted"
    assert f"_{name}" in (pub.__doc__ or ""), f"kernels.{name} does not say which kernel it checks"


@settings(max_examples=60, deadline=None)
@given(taps=st.integers(1, 16), n=st.integers(1, 60), mu=st.floats(0.0, 0.2),
       leak=st.sampled_from([0.0, 1e-3]), normalise=st.booleans(), clamp=st.sampled_from([0.0, 0.4]),
       seed=st.integers(0, 2**31 - 1))
def test_lms_step_wrapper_equals_eq_11_12(taps, n, mu, leak, normalise, clamp, seed):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=n)
    p = rng.normal(size=n)
    y0, e0, _, w0 = numpy_paper_lms(x, p, taps, mu, leak, normalise, 1e-6, clamp)
    w = np.zeros(taps)
    buf = np.zeros(2 * taps)
    pos = 0
    for k in range(n):
        pos, y, e = K.lms_step(w, buf, pos, taps, x[k], p[k], mu, leak, normalise, 1e-6, clamp)
        assert y == pytest.approx(y0[k], rel=1e-9, abs=1e-9)
        assert e == pytest.approx(e0[k], rel=1e-9, abs=1e-9)
    np.testing.assert_allclose(w, w0, rtol=1e-9, atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(v=st.one_of(finite, st.just(math.nan), st.just(math.inf), st.just(-math.inf)),
       lim=st.floats(0, 10), gain=st.floats(0, 1), step=st.floats(0, 2), on=st.booleans())
def test_clamp_and_fade_gain_match_numpy(v, lim, gain, step, on):
    want = 0.0 if math.isnan(v) else float(np.clip(v, -lim, lim))
    assert K.clamp(v, lim) == want
    g = K.fade_gain(gain, on, step)
    assert g == float(np.clip(gain + (step if on else -step), 0.0, 1.0))


@settings(max_examples=60, deadline=None)
@given(vals=st.lists(finite, min_size=1, max_size=40), data=st.data())
def test_window_wrappers_match_numpy_at_any_offset(vals, data):
    a = np.asarray(vals)
    n = data.draw(st.integers(1, a.size))
    off = data.draw(st.integers(0, a.size - n))
    win = a[off:off + n]
    assert K.window_power(a, off, n) == pytest.approx(float(win @ win), rel=1e-12, abs=1e-12)
    w = np.arange(1.0, n + 1.0)
    assert K.fir_output(w, 0, a, off, n) == pytest.approx(float(w @ win), rel=1e-12, abs=1e-12)


def _good_calls():
    buf = np.zeros(8)
    w = np.ones(4)
    return {
        "push": (buf, 0, 0, 4, 1.0),
        "fir_output": (w, 0, buf, 0, 4),
        "window_power": (buf, 0, 4),
        "lms_update": (w.copy(), 0, buf, 0, 4, 0.1, 1.0),
        "lms_step": (np.zeros(4), np.zeros(8), 0, 4, 1.0, 0.5, 0.01, 0.0, False, 1e-6, 0.0),
        "two_tap_from_gain": (0.3, -0.2, 0.5, 3),
        "quarter_period_delay": (0.5, 63),
        "sync_output": (0.1, 0.2, 1.0, 0.0),
        "sync_update": (0.1, 0.2, 0.3, 1.0, 0.0, 1.0, 0.0, 0.01, 1.0),
        "phase_correction": (0.3, 0.1, True),
        "clamp": (0.3, 1.0),
        "output_stage": (0.3, 0.0, 1.0, 1.5, 0.1),
        "fade_gain": (0.5, True, 0.1),
    }


BAD = [  # (kernel, argument index, bad value, the argument's name in the message)
    ("push", 0, np.zeros(8, dtype=np.float32), "buf"),
    ("push", 1, 1, "base"),               # base + 2n past the end
    ("push", 2, 4, "pos"),
    ("push", 4, math.nan, "x"),
    ("fir_output", 1, 1, "wo"),
    ("fir_output", 2, np.zeros((2, 4)), "buf"),
    ("window_power", 2, 9, "n"),
    ("lms_update", 5, math.inf, "step_e"),
    ("lms_update", 6, 1.5, "keep"),
    ("lms_step", 0, np.zeros(3), "w must have n = 4"),
    ("lms_step", 7, 1.0, "leak"),
    ("lms_step", 9, 0.0, "eps"),
    ("lms_step", 6, -0.1, "mu"),
    ("two_tap_from_gain", 2, 0.0, "omega_t"),
    ("two_tap_from_gain", 3, 0, "q"),
    ("quarter_period_delay", 1, 0, "qmax"),
    ("sync_output", 2, 1.5, "c"),
    ("sync_update", 7, -1.0, "mu"),
    ("phase_correction", 0, math.nan, "g_re"),
    ("clamp", 1, -1.0, "lim"),
    ("output_stage", 3, 0.0, "clamp_v"),
    ("output_stage", 1, math.nan, "prev"),
    ("fade_gain", 0, 1.5, "gain"),
]


@pytest.mark.parametrize("name, i, bad, what", BAD, ids=[f"{b[0]}-{b[3].split()[0]}" for b in BAD])
def test_wrappers_refuse_a_bad_argument_and_name_it(name, i, bad, what):
    args = list(_good_calls()[name])
    getattr(K, name)(*args)                     # the good call runs
    args[i] = bad
    with pytest.raises(ValueError, match=rf"kernels\.{name}: {what}") as err:
        getattr(K, name)(*args)
    if not isinstance(bad, np.ndarray) and "must have" not in what:
        assert repr(bad) in str(err.value), f"the message does not give the value: {err.value}"


def test_fir_output_names_the_first_non_finite_value():
    buf = np.zeros(8)
    buf[5] = math.nan
    with pytest.raises(ValueError, match=r"kernels\.fir_output: buf\[5\] = nan is not finite"):
        K.fir_output(np.ones(4), 0, buf, 3, 4)
