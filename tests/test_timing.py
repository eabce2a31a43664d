"""layla_planner.timing.tick_usage against plain finite differences (tests/oracle.py) and analytics.

``tick_usage`` is what the planner's 4 ms check, ``verify``, the daemon's safety check and
``layla report`` all judge limits with; here it is checked against differences computed in the
test itself, on trajectories whose velocity, acceleration and jerk are known in closed form.
The oracle (tests/oracle.py) is itself checked against those closed forms first.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from layla_planner.timing import finite_difference_peaks, tick_usage

from oracle import fd_usage

DT = 0.004
VMAX = np.array([2.1, 1.8, 2.2, 2.9, 2.8, 4.1])  # rad/s
AMAX = np.array([5.0, 4.0, 5.5, 9.0, 9.0, 12.0])  # rad/s²
JMAX = np.array([50.0, 40.0, 55.0, 90.0, 90.0, 120.0])  # rad/s³
LIMS = np.stack([VMAX, AMAX, JMAX])


def rest_padded(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(history, q + rest after): q seen with the robot at rest before and after it."""
    return np.repeat(q[:1], 3, axis=0), np.concatenate((q, np.repeat(q[-1:], 3, axis=0)))


def sines(n: int, amp: np.ndarray, omega: np.ndarray, phase: np.ndarray) -> np.ndarray:
    t = np.arange(n)[:, None] * DT
    return amp * np.sin(omega * t + phase)


# --- the oracle itself, against closed forms ------------------------------------------------


def test_oracle_is_exact_on_polynomials():
    """Backward differences are exact for the derivative of the matching polynomial degree."""
    t = np.arange(200)[:, None] * DT
    c = np.array([0.3, -0.2, 0.1, 0.5, -0.4, 0.25])
    lin = fd_usage(c * t + 1.0, DT, VMAX, AMAX, JMAX)
    np.testing.assert_allclose(lin.peak[0], np.abs(c), rtol=1e-9)
    assert np.abs(lin.peak[1:]).max() < 1e-6
    quad = fd_usage(c * t**2, DT, VMAX, AMAX, JMAX)
    np.testing.assert_allclose(quad.peak[1], 2 * np.abs(c), rtol=1e-7)
    assert np.abs(quad.peak[2]).max() < 1e-3
    cub = fd_usage(c * t**3, DT, VMAX, AMAX, JMAX)
    np.testing.assert_allclose(cub.peak[2], 6 * np.abs(c), rtol=1e-6)
    assert cub.tick[0] == 199 and cub.tick[1] == 199  # |v|, |a| grow with t: peak at the last row


def test_oracle_matches_sine_derivatives():
    amp = np.array([0.2, 0.1, 0.3, 0.5, 0.4, 0.6])
    om = np.array([3.0, 5.0, 2.0, 7.0, 4.0, 6.0])
    q = sines(4000, amp, om, np.zeros(6))  # 16 s: several periods of every joint
    r = fd_usage(q, DT, VMAX, AMAX, JMAX)
    for m in range(3):  # backward differences of a sine: error O(ω dt) relative
        np.testing.assert_allclose(r.peak[m], amp * om ** (m + 1), rtol=0.05)
    np.testing.assert_allclose(r.usage, (amp * om ** np.arange(1, 4)[:, None] / LIMS).max(axis=1), rtol=0.05)


def test_oracle_history_and_ignore():
    q = np.zeros((10, 6))
    q[5:, 2] = 1e-3  # one step on A3 at row 5
    r = fd_usage(q, DT, VMAX, AMAX, JMAX)
    assert r.tick[0] == 5 and r.joint[0] == 2
    assert r.peak[0, 2] == pytest.approx(1e-3 / DT)
    assert r.peak[1, 2] == pytest.approx(1e-3 / DT**2)  # ending at row 5 and (reversed) at 6
    # a step between the history and q[0] counts; differences inside the history do not
    h = np.zeros((4, 6))
    h[0, 0] = 5.0  # a jump of 5 rad inside the history, three samples at rest before q
    r = fd_usage(np.zeros((4, 6)), DT, VMAX, AMAX, JMAX, history=h)
    assert r.peak.max() == 0.0
    r = fd_usage(np.zeros((4, 6)), DT, VMAX, AMAX, JMAX, history=h[:3])  # now the jerk reaches it
    assert r.peak[2, 0] == pytest.approx(5.0 / DT**3) and r.tick[2] == 0
    r = fd_usage(np.full((4, 6), 1e-3), DT, VMAX, AMAX, JMAX, history=np.zeros((3, 6)))
    assert r.tick[0] == 0 and r.peak[0, 0] == pytest.approx(1e-3 / DT)
    assert r.peak[2, 0] == pytest.approx(2e-3 / DT**3) and r.tick[2] == 1  # Δ³ of 0, 0, x, x
    # ignoring row 5 drops every difference whose stencil touches it: the step is then unseen
    # by velocity (only |q5 - q4| and |q6 - q5| touch it, and the latter is 0 anyway)
    ign = np.zeros(10, bool)
    ign[5] = True
    r = fd_usage(q, DT, VMAX, AMAX, JMAX, ignore=ign)
    assert r.peak[0].max() == 0.0 and r.peak[1].max() == 0.0 and r.peak[2].max() == 0.0
    assert r.within()
    with pytest.raises(ValueError):
        fd_usage(np.zeros(5), DT, VMAX, AMAX, JMAX)


def test_oracle_reports_nothing_when_too_short():
    r = fd_usage(np.zeros((2, 6)), DT, VMAX, AMAX, JMAX)
    assert list(r.tick) == [1, -1, -1]
    assert "no difference" in str(r)


# --- tick_usage against the oracle ----------------------------------------------------------


def test_interior_ticks_are_backward_differences():
    """Every tick whose stencil lies inside q is |backward difference ending there| / limit."""
    rng = np.random.default_rng(7)
    q = sines(600, rng.uniform(0.05, 0.5, 6), rng.uniform(1, 8, 6), rng.uniform(0, 6, 6))
    u = tick_usage(q, DT, VMAX, AMAX, JMAX)
    assert u.shape == (3, 600, 6)
    d = q
    for m in range(3):
        d = np.diff(d, axis=0) / DT  # row r ends at q[r + m + 1]
        np.testing.assert_allclose(u[m, m + 1 : -1], np.abs(d[:-1]) / LIMS[m], rtol=1e-12, atol=1e-15)


def test_first_and_last_ticks_see_the_rest_around():
    """A course that starts and ends moving: the start/stop from rest lands on the first and
    last ticks (jumps in velocity give accelerations v/dt and jerks v/dt²)."""
    v = np.array([0.1, -0.2, 0.05, 0.3, -0.1, 0.2])  # rad/s, constant
    n = 50
    q = 0.7 + v * (np.arange(n)[:, None] * DT)
    u = tick_usage(q, DT, VMAX, AMAX, JMAX)
    # rest before: q[0] itself is at rest (its velocity difference is 0); q[1] starts moving
    np.testing.assert_allclose(u[0, 0], 0.0, atol=1e-12)
    np.testing.assert_allclose(u[0, 1:], np.broadcast_to(np.abs(v) / VMAX, (n - 1, 6)), rtol=1e-9)
    np.testing.assert_allclose(u[1, 1], np.abs(v) / DT / AMAX, rtol=1e-9)
    np.testing.assert_allclose(u[2, 1], np.abs(v) / DT**2 / JMAX, rtol=1e-9)
    np.testing.assert_allclose(u[2, 2], np.abs(v) / DT**2 / JMAX, rtol=1e-9)
    # rest after: stopping dead from v is folded onto the last tick
    np.testing.assert_allclose(u[1, -1], np.abs(v) / DT / AMAX, rtol=1e-9)
    np.testing.assert_allclose(u[2, -1], np.abs(v) / DT**2 / JMAX, rtol=1e-9)
    np.testing.assert_allclose(u[1, 3:-1], 0.0, atol=1e-9)
    # and it is the peak the oracle sees on the rest-padded samples
    h, qq = rest_padded(q)
    r = fd_usage(qq, DT, VMAX, AMAX, JMAX, history=h)
    np.testing.assert_allclose(u.max(axis=1) * LIMS, r.peak, rtol=1e-12)


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 40), seed=st.integers(0, 2**32 - 1))
def test_peaks_equal_the_oracle_at_rest_before_and_after(n, seed):
    """For any samples (including 1, 2, 3 of them), the per-joint peaks of tick_usage equal the
    oracle's peaks over the samples with rest before (history) and after (appended)."""
    q = np.random.default_rng(seed).normal(0.0, 1e-3, (n, 6)) + 0.5
    u = tick_usage(q, DT, VMAX, AMAX, JMAX)
    h, qq = rest_padded(q)
    r = fd_usage(qq, DT, VMAX, AMAX, JMAX, history=h)
    np.testing.assert_allclose(u.max(axis=1) * LIMS, r.peak, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(u.max(axis=(1, 2)), r.usage, rtol=1e-12, atol=1e-15)


def test_history_prepended_is_a_continued_stream():
    """tick_usage of history + block, restricted to the block, is what the oracle sees for the
    block continuing from that history (the way the daemon checks a block against the commands
    already sent)."""
    rng = np.random.default_rng(3)
    full = sines(300, rng.uniform(0.05, 0.3, 6), rng.uniform(1, 6, 6), rng.uniform(0, 6, 6))
    hist, block = full[:200], full[200:]
    u = tick_usage(full, DT, VMAX, AMAX, JMAX)[:, 200:-1]  # last tick folds in the rest after
    r = fd_usage(block[:-1], DT, VMAX, AMAX, JMAX, history=hist[-3:])
    np.testing.assert_allclose(u.max(axis=1) * LIMS, r.peak, rtol=1e-12)
    # a longer history changes nothing: only the last three samples reach into the block
    r_long = fd_usage(block[:-1], DT, VMAX, AMAX, JMAX, history=hist)
    np.testing.assert_array_equal(r_long.peak, r.peak)


def test_rest_to_rest_smooth_move_stays_within_its_analytic_peaks():
    """A septic smoothstep (zero velocity, acceleration and jerk at both ends) over T: the 4 ms
    differences never exceed the continuous peaks (a backward difference is a weighted mean of
    the derivative over its stencil) and come within O(dt) of them."""
    T, n = 1.2, 301  # 300 steps of 4 ms
    dist = np.array([0.8, -0.5, 0.6, 1.5, -1.0, 2.0])  # rad
    p = np.polynomial.Polynomial([0, 0, 0, 0, 35, -84, 70, -20])  # s(τ), τ ∈ [0, 1]
    tau = np.arange(n) * DT / T
    q = 0.3 + dist * p(tau)[:, None]
    fine = np.linspace(0, 1, 200001)
    exact = np.stack([np.abs(p.deriv(m + 1)(fine)).max() * np.abs(dist) / T ** (m + 1) for m in range(3)])
    u = tick_usage(q, DT, VMAX, AMAX, JMAX)
    got = u.max(axis=1) * LIMS
    assert np.all(got <= exact * (1 + 1e-7))
    np.testing.assert_allclose(got, exact, rtol=0.02)
    # rest-to-rest: the rest around adds nothing, the oracle on q alone (no padding) sees the
    # same peaks; and so does timing.finite_difference_peaks
    r = fd_usage(q, DT, VMAX, AMAX, JMAX)
    np.testing.assert_allclose(r.peak, got, rtol=1e-9)
    np.testing.assert_allclose(np.stack(finite_difference_peaks(q, DT)), r.peak, rtol=1e-12)


def test_start_with_acceleration_shows_a_jerk_spike_at_the_first_tick():
    """1 − cos from rest: zero velocity but acceleration A ω² at t = 0, so the jerk from rest
    jumps by about A ω² / dt on the first ticks."""
    A, om = 0.2, 4.0
    t = np.arange(200) * DT
    q = np.repeat((A * (1 - np.cos(om * t)))[:, None], 6, axis=1)
    u = tick_usage(q, DT, VMAX, AMAX, JMAX)
    jerk = u[2, :-1, 0] * JMAX[0]  # (the last tick holds the dead stop from moving)
    assert int(np.argmax(jerk)) in (1, 2)
    assert jerk.max() == pytest.approx(A * om**2 / DT / 2, rel=0.05)  # half the step on each of 2 ticks
    assert jerk[5:-5].max() == pytest.approx(A * om**3, rel=0.05)  # then the analytic jerk


def test_double_step_is_seen_by_both():
    """The abort-splice defect of issue 18: one tick skipped at constant speed (q jumps two steps)
    gives acceleration v/dt and jerk 2v/dt² at the splice; both tick_usage and the oracle see it
    at the same tick."""
    v = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.38])  # rad/s, A6 at about laydown rates
    q = 0.1 + v * (np.arange(100)[:, None] * DT)
    q[60:] += v * DT  # tick 60 gets the sample meant for 61
    u = tick_usage(q, DT, VMAX, AMAX, JMAX)
    r = fd_usage(q, DT, VMAX, AMAX, JMAX)
    assert r.tick[1] in (60, 61) and r.joint[1] == 5  # +v/dt ending at 60, −v/dt at 61
    assert r.tick[2] == 61  # jerk +v/dt², −2v/dt², +v/dt² ending at 60, 61, 62
    assert r.peak[1, 5] == pytest.approx(v[5] / DT, rel=1e-9)
    assert r.peak[2, 5] == pytest.approx(2 * v[5] / DT**2, rel=1e-9)
    # tick_usage also sees the start from / stop to rest at the ends (v/dt as well): look inside
    assert 5 + int(np.argmax(u[1, 5:-5, 5])) in (60, 61)
    assert 5 + int(np.argmax(u[2, 5:-5, 5])) == 61
    np.testing.assert_allclose(u[1:, 60:62, 5].max(axis=1) * LIMS[1:, 5], r.peak[1:, 5], rtol=1e-9)
    assert not r.within() and "tick 61 A6" in str(r)
