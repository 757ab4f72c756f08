"""Tests for lepex_ros.ros.params: the schema declared on a real, in-process rclpy node."""

import math
import os

import pytest
import rclpy
from rcl_interfaces.msg import ParameterType
from rclpy.context import Context
from rclpy.node import Node
from rclpy.parameter import Parameter

from lepex_ros.core.params import SCHEMA, ParameterError
from lepex_ros.ros.params import declare_schema, descriptor

# A domain of our own (40..89, by process) so that parallel runs and other ROS tests do not
# see these nodes; discovery restricted to this host.
DOMAIN_ID = str(40 + os.getpid() % 50)

_ROS_TYPE = {float: ParameterType.PARAMETER_DOUBLE, int: ParameterType.PARAMETER_INTEGER,
             bool: ParameterType.PARAMETER_BOOL, str: ParameterType.PARAMETER_STRING}


@pytest.fixture
def ros_env(monkeypatch):
    """The ROS environment, set before any rclpy.init (restored after the test)."""
    monkeypatch.setenv("ROS_DOMAIN_ID", DOMAIN_ID)
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")


@pytest.fixture
def make_node(ros_env):
    """``make_node(name, args=None, **node_kwargs)``: a node in its own initialised context."""
    made = []

    def make(name="test_node", args=None, **kwargs):
        ctx = Context()
        rclpy.init(args=args, context=ctx)
        node = Node(name, context=ctx, **kwargs)
        made.append((ctx, node))
        return node

    yield make
    for ctx, node in made:
        node.destroy_node()
        rclpy.shutdown(context=ctx)


@pytest.fixture
def node_bridge(make_node):
    node = make_node()
    return node, declare_schema(node)


def _set(node, key, value):
    [result] = node.set_parameters([Parameter(key, value=value)])
    return result


# ---------------------------------------------------------------- declaration
def test_every_key_declared_with_default_and_descriptor(node_bridge):
    node, bridge = node_bridge
    assert bridge.config.flat() == {k: s.default for k, s in SCHEMA.items()}
    for key, spec in SCHEMA.items():
        assert node.has_parameter(key), key
        assert node.get_parameter(key).value == spec.default, key
        d = node.describe_parameter(key)
        assert d.type == _ROS_TYPE[spec.type], key
        assert d.read_only is (not spec.runtime), key
        assert spec.unit in d.description and spec.paper in d.description, key
        assert spec.allowed() in d.additional_constraints, key
        if spec.type is float and spec.lo is not None and spec.hi is not None:
            [r] = d.floating_point_range
            assert (r.from_value, r.to_value) == (spec.lo, spec.hi), key
            assert not d.integer_range
        elif spec.type is int:
            [r] = d.integer_range
            assert (r.from_value, r.to_value) == (spec.lo, spec.hi), key
            assert not d.floating_point_range
        else:
            assert not d.floating_point_range and not d.integer_range, key
        if spec.lo_open:
            assert "excluded" in d.additional_constraints, key


def test_descriptor_standalone():
    d = descriptor(SCHEMA["controller.K2"])
    assert d.name == "controller.K2"
    assert d.type == ParameterType.PARAMETER_DOUBLE
    assert "1/s" in d.description and "Table 1" in d.description
    assert d.floating_point_range[0].from_value == 1.0
    assert "(1, 1e+06]" in d.additional_constraints and "excluded" in d.additional_constraints
    choice = descriptor(SCHEMA["pid.tuning"])
    assert choice.type == ParameterType.PARAMETER_STRING and "'simc'" in choice.additional_constraints


def test_groups_subset(make_node):
    node = make_node()
    bridge = declare_schema(node, groups=["controller"], overrides={"plant.mass_kg": 50.0})
    assert node.has_parameter("controller.K2") and not node.has_parameter("plant.mass_kg")
    assert bridge.config.plant.mass_kg == 50.0  # undeclared groups keep overrides / defaults
    with pytest.raises(ParameterError, match="nosuchgroup"):
        declare_schema(make_node("other_node"), groups=["nosuchgroup"])


# ---------------------------------------------------------------- runtime changes
def test_out_of_range_refused_old_value_kept(node_bridge):
    node, bridge = node_bridge
    result = _set(node, "controller.K2", 0.5)
    assert not result.successful
    # Refused by rclpy's closed descriptor range before our callback runs:
    # "Parameter controller.K2 out of range Min: 1.0, Max: 1000000.0, value: 0.5".
    assert "controller.K2" in result.reason and "out of range" in result.reason
    assert node.get_parameter("controller.K2").value == 24.0
    assert bridge.config.controller.K2 == 24.0


def test_open_lower_bound_refused_by_schema(node_bridge):
    node, bridge = node_bridge
    # K2 = 1 is inside ROS's closed range [1, 1e6] but violates K2 > 1 (Theorem 2): our
    # callback refuses it with the ParameterError message.
    result = _set(node, "controller.K2", 1.0)
    assert not result.successful
    assert "controller.K2" in result.reason and "(1, 1e+06]" in result.reason
    assert node.get_parameter("controller.K2").value == 24.0


def test_valid_change_updates_config_and_calls_on_change(node_bridge):
    node, bridge = node_bridge
    seen = []
    bridge.on_change.append(lambda cfg, changes: seen.append((cfg.controller.K2, changes)))
    result = _set(node, "controller.K2", 30.0)
    assert result.successful, result.reason
    assert node.get_parameter("controller.K2").value == 30.0
    assert bridge.config.controller.K2 == 30.0
    assert seen == [(30.0, {"controller.K2": 30.0})]


def test_wrong_type_refused_old_value_kept(node_bridge):
    # rclpy Jazzy (7.1.x) behaviour, checked: the descriptor has a fixed type (not
    # dynamic_typing), so Node.set_parameters does NOT raise and our callback is never called;
    # rclpy returns SetParametersResult(successful=False,
    # reason="Wrong parameter type, expected 'Type.DOUBLE' got 'Type.STRING'") and keeps the
    # old value. (Only at declaration, i.e. for a start-up override, does rclpy raise
    # InvalidParameterTypeException; see test_startup_wrong_type_raises.) An int for a double
    # is refused the same way.
    node, bridge = node_bridge
    for bad in ("thirty", 30):
        result = _set(node, "controller.K2", bad)
        assert not result.successful
        assert "Wrong parameter type" in result.reason
        assert node.get_parameter("controller.K2").value == 24.0
    assert bridge.config.controller.K2 == 24.0


def test_cross_constraint_refused(node_bridge):
    node, bridge = node_bridge
    result = _set(node, "controller.feedback_pole_slow_rad_s", 5000.0)  # > fast = 4000
    assert not result.successful
    assert "controller.feedback_pole_slow_rad_s" in result.reason
    assert "violates a constraint" in result.reason and "feedback_pole_fast_rad_s" in result.reason
    assert "(set_parameters)" in result.reason
    assert node.get_parameter("controller.feedback_pole_slow_rad_s").value == 600.0
    assert bridge.config.controller.feedback_pole_slow_rad_s == 600.0


def test_atomic_change_checked_as_a_whole(node_bridge):
    node, bridge = node_bridge
    # slow = 5000 alone violates slow <= fast (= 4000); set together with fast = 8000 it is fine.
    result = node.set_parameters_atomically([
        Parameter("controller.feedback_pole_fast_rad_s", value=8000.0),
        Parameter("controller.feedback_pole_slow_rad_s", value=5000.0)])
    assert result.successful, result.reason
    assert bridge.config.controller.feedback_pole_slow_rad_s == 5000.0
    assert bridge.config.controller.feedback_pole_fast_rad_s == 8000.0


def test_non_schema_parameters_left_alone(node_bridge):
    node, bridge = node_bridge
    node.declare_parameter("my_topic", "force")
    assert _set(node, "my_topic", "other").successful
    assert _set(node, "use_sim_time", True).successful
    assert bridge.config.controller.K2 == 24.0


# ---------------------------------------------------------------- start-up values
def test_startup_out_of_range_raises(make_node):
    node = make_node(parameter_overrides=[Parameter("controller.K2", value=0.5)])
    with pytest.raises(ParameterError, match=r"controller\.K2") as info:
        declare_schema(node)
    assert info.value.key == "controller.K2" and info.value.value == 0.5


def test_startup_open_bound_and_constraint_raise(make_node):
    node = make_node(parameter_overrides=[Parameter("controller.K2", value=1.0)])
    with pytest.raises(ParameterError, match=r"controller\.K2"):
        declare_schema(node)
    node = make_node("other_node", parameter_overrides=[
        Parameter("observer.pole_slow_rad_s", value=15000.0)])  # > pole_fast = 12000
    with pytest.raises(ParameterError, match=r"observer\.pole_slow_rad_s.*violates a constraint"):
        declare_schema(node)


def test_startup_wrong_type_raises(make_node):
    # rclpy raises InvalidParameterTypeException from declare_parameter; declare_schema turns
    # it into a ParameterError naming the key.
    node = make_node(parameter_overrides=[Parameter("controller.K2", value="high")])
    with pytest.raises(ParameterError, match=r"controller\.K2: wrong type"):
        declare_schema(node)
    # An integer for a double (``K2: 20`` in a YAML file) is a ROS type error too.
    node = make_node("other_node", parameter_overrides=[Parameter("controller.K2", value=20)])
    with pytest.raises(ParameterError, match=r"controller\.K2: wrong type.*DOUBLE"):
        declare_schema(node)


def test_overrides_argument_and_node_overrides_win(make_node):
    node = make_node(parameter_overrides=[Parameter("controller.K2", value=22.0)])
    bridge = declare_schema(node, overrides={"controller.K2": 26.0, "controller.K1": 500.0})
    assert bridge.config.controller.K2 == 22.0  # the node's own override wins over `overrides`
    assert bridge.config.controller.K1 == 500.0
    assert node.get_parameter("controller.K1").value == 500.0
    with pytest.raises(ParameterError, match=r"controller\.nope"):
        declare_schema(make_node("other_node"), overrides={"controller.nope": 1.0})


def test_params_file(make_node, tmp_path):
    path = tmp_path / "params.yaml"
    path.write_text("test_node:\n  ros__parameters:\n    controller:\n      K2: 20.0\n"
                    "    plant:\n      bulk_modulus_Pa: 1.6e9\n")
    node = make_node("test_node", args=["--ros-args", "--params-file", str(path)])
    bridge = declare_schema(node)
    # rclpy flattens the nested YAML groups into dotted names, matching the schema keys.
    assert node.get_parameter("controller.K2").value == 20.0
    assert bridge.config.controller.K2 == 20.0
    assert math.isclose(bridge.config.plant.bulk_modulus_Pa, 1.6e9)
