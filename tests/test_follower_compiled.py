"""The compiled follower (``FollowerParams.compiled``, the default) against the same equations on
Python floats: equal to the bit, on random samples and on the paper's runs."""

from __future__ import annotations

import dataclasses
import functools
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bus_tools.host.compiler import NO_COMPILE_ENV, compiled_function
from ecu.follower import (INPUT_NAMES, OUTPUT_NAMES, CompiledFollower, FollowerParams,
                          FollowerState, Measurement, _compiled_follower, follower_function,
                          follower_step, prepare)

COMPILED = FollowerParams()
PYTHON = FollowerParams(compiled=False)
prepare(COMPILED)  # built now: the steps below run compiled from the first


def bits(values) -> list[str]:
    """Each float as its hexadecimal form: equal strings are equal bits (and -0.0 != 0.0)."""
    return [float(v).hex() for v in values]


def output_bits(out) -> list[str]:
    return bits([out.steer_rate_radps, *out.brake_torque_nm, out.theta_s, out.theta_v,
                 out.mz_des, out.mz_est, out.lambda_, out.alpha_star_rear, out.alpha_des_rear,
                 *out.alpha_star_front, *out.alpha_des_front])


def state_bits(state: FollowerState) -> list[str]:
    return bits([state.lambda_, state.alpha_des_rear, *state.alpha_des_front,
                 *state.brake_torque_nm, float(state.initialised)])


def test_the_default_is_compiled_and_the_function_has_the_documented_layout():
    assert COMPILED.compiled
    fn = follower_function(COMPILED)
    assert fn.size1_in(0) == len(INPUT_NAMES) + 1  # + the exponent of square
    assert fn.size1_out(0) == len(OUTPUT_NAMES)


loads = st.one_of(st.floats(0.0, 12000.0), st.sampled_from([0.0, 0.5, 1.0, 1.0000001]))
small_angle = st.floats(-0.4, 0.4)
samples = st.builds(
    Measurement, dpsi=st.floats(-1.0, 1.0), vx=st.floats(-2.0, 40.0), vy=st.floats(-5.0, 5.0),
    r=st.floats(-2.0, 2.0), delta=small_angle, vx_dot=st.floats(-15.0, 5.0),
    vy_dot=st.floats(-15.0, 15.0), alpha=st.tuples(small_angle, small_angle, small_angle,
                                                    small_angle),
    fz=st.tuples(loads, loads, loads, loads))
references = st.tuples(st.floats(-12.0, 0.0), st.floats(-10.0, 10.0), st.floats(-1.4, 1.4))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(steps=st.lists(st.tuples(samples, references), min_size=1, max_size=6),
       dt_s=st.sampled_from([1e-3, 2e-3, 1e-4]))
def test_compiled_equals_python_on_random_samples(steps, dt_s):
    """A few steps from a fresh state (the first initialises the rear filter), then the state
    each carries to the next: outputs and state equal to the bit."""
    compiled_state, python_state = FollowerState(), FollowerState()
    for meas, (av, a_perp, sigma) in steps:
        compiled = follower_step(COMPILED, compiled_state, meas, av, a_perp, sigma, dt_s)
        python = follower_step(PYTHON, python_state, meas, av, a_perp, sigma, dt_s)
        assert output_bits(compiled) == output_bits(python)
        assert state_bits(compiled_state) == state_bits(python_state)


@functools.cache
def _interpreted() -> CompiledFollower:
    return CompiledFollower(follower_function(COMPILED))


@settings(max_examples=100, deadline=None)
@given(meas=samples, reference=references)
def test_the_interpreted_function_equals_the_compiled_one(meas, reference):
    """Without a compiler (or with $MOOSE_HIL_NO_COMPILE=1) the step runs the same function on
    CasADi's virtual machine: the same bits."""
    interpreted = _interpreted()
    compiled = follower_step(COMPILED, FollowerState(), meas, *reference, 1e-3)
    values = [meas.dpsi, meas.vx, meas.vy, meas.r, meas.delta, meas.vx_dot, meas.vy_dot,
              *meas.alpha, *meas.fz, *reference, 1e-3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
              0.0]
    struct.pack_into(f"{len(values)}d", interpreted.inputs, 0, *values)
    interpreted.evaluate()
    assert bits(struct.unpack_from(f"{len(OUTPUT_NAMES)}d", interpreted.outputs)) == \
        output_bits(compiled)


def test_an_unprepared_follower_runs_on_python_floats_until_its_function_is_built():
    """The first step of parameters not prepared starts the build on a thread and does not
    wait for it; the steps meanwhile and after give what the Python floats give."""
    import time
    params = dataclasses.replace(COMPILED, k_steer=COMPILED.k_steer + 1.0)
    meas = Measurement(dpsi=0.02, vx=22.0, vy=0.4, r=0.2, delta=0.03, vx_dot=-8.0,
                       vy_dot=2.0, alpha=(0.02, 0.03, 0.01, 0.01),
                       fz=(6500.0, 6000.0, 3500.0, 3000.0))
    state = FollowerState()
    python_state = FollowerState()
    python_params = dataclasses.replace(params, compiled=False)
    assert _compiled_follower(params) is None  # being built
    deadline = time.monotonic() + 60.0
    steps = 0
    while _compiled_follower(params) is None or steps < 3:
        out = follower_step(params, state, meas, -7.0, 4.0, 0.05, 1e-3)
        expected = follower_step(python_params, python_state, meas, -7.0, 4.0, 0.05, 1e-3)
        assert output_bits(out) == output_bits(expected)
        steps += 1
        assert time.monotonic() < deadline
        time.sleep(0.001)
    assert _compiled_follower(params) is not None


def test_no_compile_switch_keeps_the_interpreted_function(monkeypatch):
    monkeypatch.setenv(NO_COMPILE_ENV, "1")
    assert compiled_function(follower_function(COMPILED), "ecu") is None


def test_other_parameters_get_their_own_function():
    """A follower of other parameters (a wetter road's friction, ecu/variants.py) is not the
    default's: each set of parameters compiles its own equations."""
    wet = dataclasses.replace(COMPILED, mux=tuple(0.5 * m for m in COMPILED.mux),
                              muy=tuple(0.5 * m for m in COMPILED.muy))
    prepare(wet)
    assert _compiled_follower(wet) is not _compiled_follower(COMPILED)
    meas = Measurement(dpsi=0.0, vx=25.0, vy=0.0, r=0.0, delta=0.0, vx_dot=-5.0, vy_dot=0.0,
                       alpha=(0.0, 0.0, 0.0, 0.0), fz=(7000.0, 7000.0, 3300.0, 3300.0))
    dry_out = follower_step(COMPILED, FollowerState(), meas, -10.0, 0.0, 0.0, 1e-3)
    wet_out = follower_step(wet, FollowerState(), meas, -10.0, 0.0, 0.0, 1e-3)
    python_wet = follower_step(dataclasses.replace(wet, compiled=False), FollowerState(), meas,
                               -10.0, 0.0, 0.0, 1e-3)
    assert wet_out.brake_torque_nm[0] == pytest.approx(0.5 * dry_out.brake_torque_nm[0])
    assert output_bits(wet_out) == output_bits(python_wet)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["straight", "left", "right", "moving"])
def test_the_papers_runs_are_the_same_to_the_bit_with_the_python_follower(name):
    """The paper's four runs (tests/test_closed_loop.py) with the compiled follower and with
    the Python one: every trace column, every plan."""
    from bus_tools.app.closed_loop import run_closed_loop
    from ecu.controller import ControllerSettings
    from plant.scenario import BUILTIN_SCENARIOS
    compiled = run_closed_loop(BUILTIN_SCENARIOS[name], ControllerSettings())
    python = run_closed_loop(BUILTIN_SCENARIOS[name], ControllerSettings(follower=PYTHON))
    ours = np.column_stack(list(compiled.trace.columns().values()))
    theirs = np.column_stack(list(python.trace.columns().values()))
    assert ours.shape == theirs.shape
    assert np.array_equal(ours.view(np.int64), theirs.view(np.int64))
    assert [(r.plan_id, r.start_s_m, r.objective) for r in compiled.controller.records] == \
        [(r.plan_id, r.start_s_m, r.objective) for r in python.controller.records]
