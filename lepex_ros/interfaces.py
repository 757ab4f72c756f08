"""The topic contract in code (docs/ros_interfaces.md in prose): names, types, field layouts.

ROS-free, so the nodes, the conversions and the offline analysis share one definition.
"""
MEASUREMENT_TOPIC = "/lepex/measurement"
SIM_TRUTH_TOPIC = "/lepex/sim_truth"
ESTIMATE_TOPIC = "/lepex/estimate"
REFERENCE_TOPIC = "/lepex/reference"
COMMAND_TOPIC = "/lepex/valve_command"
CLOCK_TOPIC = "/clock"
DIAGNOSTICS_TOPIC = "/diagnostics"

JOINT_STATE = "sensor_msgs/msg/JointState"
JOINT_TRAJECTORY = "trajectory_msgs/msg/JointTrajectory"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"

LOOP_TOPIC_TYPES = {
    MEASUREMENT_TOPIC: JOINT_STATE,
    SIM_TRUTH_TOPIC: JOINT_STATE,
    ESTIMATE_TOPIC: JOINT_STATE,
    REFERENCE_TOPIC: JOINT_TRAJECTORY,
    COMMAND_TOPIC: JOINT_STATE,
}
RECORDED_TOPICS = {**LOOP_TOPIC_TYPES, DIAGNOSTICS_TOPIC: DIAGNOSTIC_ARRAY}

# JointState `name` layouts (position / velocity / effort meanings: docs/ros_interfaces.md)
MEASUREMENT_NAMES = ["ankle", "cylinder", "load_force", "pressure_A", "pressure_B", "valve"]
TRUTH_NAMES = ["load_force", "spool"]
ESTIMATE_NAMES = ["load_force", "spool"]
COMMAND_NAMES = ["valve"]
REFERENCE_JOINT = "load_force"
