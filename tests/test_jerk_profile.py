"""The vectorised ruckig sampler against ruckig's own ``at_time``, on random inputs of every kind
LayLa plans: position targets, velocity-interface stops, time-synchronised and independent DOFs,
start states outside the limits (ruckig's brake pre-trajectory)."""

from __future__ import annotations

import numpy as np
import pytest

from layla_planner.jerk_profile import (
    ControlInterface,
    InputParameter,
    RuckigError,
    Synchronization,
    calculate,
    sample,
    sample_ticks,
)


def _random_input(rng: np.random.Generator, kind: str) -> InputParameter:
    n = 6
    inp = InputParameter(n)
    vmax, amax, jmax = rng.uniform(0.5, 2.0, n), rng.uniform(1.0, 5.0, n), rng.uniform(5.0, 50.0, n)
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = vmax.tolist(), amax.tolist(), jmax.tolist()
    inp.current_position = rng.uniform(-2, 2, n).tolist()
    v0 = rng.uniform(-0.9, 0.9, n) * vmax
    a0 = rng.uniform(-0.9, 0.9, n) * amax
    if kind == "brake":  # start faster than the limits: ruckig brakes first
        v0 = v0 + np.sign(v0) * vmax
        a0 = a0 + np.sign(a0) * amax
    inp.current_velocity, inp.current_acceleration = v0.tolist(), a0.tolist()
    if kind == "stop":
        inp.control_interface = ControlInterface.Velocity
        inp.synchronization = Synchronization.No
        inp.target_velocity = [0.0] * n
    else:
        inp.target_position = rng.uniform(-2, 2, n).tolist()
        inp.synchronization = Synchronization.Time if kind == "sync" else Synchronization.No
    return inp


@pytest.mark.parametrize("kind", ["sync", "independent", "stop", "brake"])
def test_sample_equals_at_time(kind):
    rng = np.random.default_rng({"sync": 1, "independent": 2, "stop": 3, "brake": 4}[kind])
    worst = 0.0
    braked = 0
    for _ in range(40):
        traj = calculate(_random_input(rng, kind))
        braked += any(p.brake is not None and p.brake.duration > 0 for p in traj.profiles[0])
        t = np.concatenate([np.linspace(0.0, traj.duration * 1.2, 397), [traj.duration]])
        pos, vel, acc = sample(traj, t)
        ref = [traj.at_time(float(x)) for x in t]
        for k, got in enumerate((pos, vel, acc)):
            want = np.array([r[k] for r in ref])
            worst = max(worst, float(np.max(np.abs(got - want))))
    assert worst < 1e-9, worst
    if kind == "brake":
        assert braked > 20  # the brake pre-trajectory really was exercised


def test_sample_ticks_are_the_ticks_after_the_start():
    inp = _random_input(np.random.default_rng(5), "sync")
    traj = calculate(inp)
    q = sample_ticks(traj, 0.004, 10)
    assert q.shape == (10, 6)
    assert np.allclose(q[3], traj.at_time(0.016)[0], atol=1e-12)


def test_an_impossible_input_names_ruckigs_reason():
    inp = InputParameter(1)
    inp.current_position, inp.target_position = [0.0], [1.0]
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = [1.0], [1.0], [-1.0]  # negative jerk limit
    with pytest.raises(RuckigError):
        calculate(inp)
