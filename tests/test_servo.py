"""The Servo Protocol: every built-in servo follows it, its state is explicit, live for arrays, and pickles."""

import copy
import pickle

import numpy as np
import pytest

from wmr_gym.model import SCALAR_OPS, RobotParams
from wmr_gym.servo import SERVOS, ADRCServo, IdealServo, PIServo, Servo

ROBOT = RobotParams()


@pytest.mark.parametrize("name", list(SERVOS))
def test_every_builtin_servo_follows_the_protocol(name):
    cls = SERVOS[name]
    assert cls.name == name
    servo = cls(ROBOT, ops=SCALAR_OPS)
    assert isinstance(servo, Servo)
    assert isinstance(cls.is_ideal, bool) and isinstance(cls.has_estimate, bool)
    servo.reset(0.5, -0.2)
    assert len(servo.get_state()) == len(cls.state_names)
    estimate = servo.disturbance_estimate()
    assert (estimate is not None) == cls.has_estimate


def test_state_names_are_the_documented_order():
    assert ADRCServo.state_names == ("z1_v", "z2_v", "z1_w", "z2_w")
    assert PIServo.state_names == ("integral_v", "integral_w")
    assert IdealServo.state_names == ()
    assert (ADRCServo.is_ideal, PIServo.is_ideal, IdealServo.is_ideal) == (False, False, True)
    assert (ADRCServo.has_estimate, PIServo.has_estimate, IdealServo.has_estimate) == (True, False, False)


def _run(servo, steps=50, v=0.3, w=-0.1):
    for _ in range(steps):
        tau1, tau2 = servo.forces(1.0, 0.5, v, w)
        servo.update(1.0, 0.5, v, w, tau1, tau2, 1e-3)
        v, w = v + 1e-3 * tau1 / ROBOT.m, w + 1e-3 * tau2 / ROBOT.reduced_inertia
    return v, w


@pytest.mark.parametrize("name", ["adrc", "pi"])
def test_adrc_state_is_the_eso_and_pi_state_the_integrals(name):
    servo = SERVOS[name](ROBOT)
    servo.reset(0.3, -0.1)
    if name == "adrc":
        assert servo.get_state() == (0.3, 0.0, -0.1, 0.0)  # z1 starts at the measurement, z2 at zero
        _run(servo)
        assert servo.get_state()[1] == servo.disturbance_estimate()[0]
        assert servo.get_state()[3] == servo.disturbance_estimate()[1]
    else:
        assert servo.get_state() == (0.0, 0.0)
        _run(servo, steps=1)
        assert servo.get_state() == pytest.approx((1e-3 * 0.7, 1e-3 * 0.6))


@pytest.mark.parametrize("name", ["adrc", "pi"])
def test_set_state_restores_a_trajectory_bit_for_bit(name):
    servo = SERVOS[name](ROBOT)
    servo.reset(0.3, -0.1)
    _run(servo, 20)
    saved = servo.get_state()
    after = _run(servo, 30)
    servo.set_state(saved)
    assert _run(servo, 30) == after
    with pytest.raises(ValueError, match="set_state needs"):
        servo.set_state(saved[:-1])


@pytest.mark.parametrize("name", ["adrc", "pi"])
def test_array_state_is_live_so_lanes_can_be_reset_from_a_fresh_servo(name):
    n, lanes = 5, np.array([1, 3])
    servo = SERVOS[name](ROBOT, ops=np)
    servo.reset(np.linspace(0, 1, n), np.linspace(-1, 0, n))
    _run(servo, 10, v=np.full(n, 0.2), w=np.full(n, 0.1))
    fresh = SERVOS[name](ROBOT, ops=np)
    fresh.reset(np.array([0.7, 0.9]), np.array([-0.3, 0.4]))
    kept = [a.copy() for a in servo.get_state()]
    for live, new in zip(servo.get_state(), fresh.get_state()):
        live[lanes] = new
    for i, (now, before, new) in enumerate(zip(servo.get_state(), kept, fresh.get_state())):
        assert np.array_equal(now[lanes], new)
        assert np.array_equal(np.delete(now, lanes), np.delete(before, lanes)), servo.state_names[i]


@pytest.mark.parametrize("name", list(SERVOS))
@pytest.mark.parametrize("ops", [SCALAR_OPS, np], ids=["floats", "numpy"])
def test_servos_pickle_and_deepcopy_into_the_same_trajectory(name, ops):
    servo = SERVOS[name](ROBOT, ops=ops)
    x = np.array([0.3, 0.4]) if ops is np else 0.3
    servo.reset(x, x * 0.5)
    for clone in (pickle.loads(pickle.dumps(servo)), copy.deepcopy(servo)):
        assert isinstance(clone, Servo)
        if name == "ideal":
            assert clone.get_state() == ()
            continue
        ref = copy.deepcopy(servo)
        assert np.array_equal(np.asarray(_run(clone, 10, x, x)), np.asarray(_run(ref, 10, x, x)))
