# DAQ channel map and calibration of the paper rig (hydraulic_driver `backend: daq`; docs/rig.md).
# Conversions: physical = gain * volts + offset (inputs); D/A volts = (u - offset) / gain (valve).
# A converter maps range_min_V .. range_max_V onto counts 0 .. 2**bits - 1 (16-bit A/D and D/A, Sec. 4.2).
# Transducer figures below are the assumed rig's (the paper names none): change them to the
# data sheets / a calibration of your rig.
device:
  driver: comedi                  # comedi | emulated (lepex run --device overrides it)
  filename: /dev/comedi0
  analog_input_subdevice: -1      # -1: the first AI / AO / DIO subdevice of the card
  analog_output_subdevice: -1
  digital_subdevice: -1
  emulator_socket: ""             # '' : /tmp/lepex_rig_emulator_<uid>.sock
  read_timeout_s: 0.002
analog_inputs:
  pressure_A:                     # 0..21 MPa transducer, live zero: 1 V = 0 Pa, 9 V = 21 MPa (0 V: open wire)
    channel: 0
    range_min_V: 0.0
    range_max_V: 10.0
    bits: 16
    units: Pa
    gain: 2.625e6                 # Pa/V
    offset: -2.625e6              # Pa at 0 V
    physical_min: -0.5e6
    physical_max: 21.5e6
    max_rate: 5.0e9               # Pa/s: 5 MPa in one sample is a spike (tracking needs ~6 kPa/sample)
    frozen_samples: 25            # the transducer noise (~1 LSB) never repeats 25 times
    noise_std: 420.0              # Pa, emulator only (as the `robust` scenario's sensors)
  pressure_B:
    channel: 1
    range_min_V: 0.0
    range_max_V: 10.0
    bits: 16
    units: Pa
    gain: 2.625e6
    offset: -2.625e6
    physical_min: -0.5e6
    physical_max: 21.5e6
    max_rate: 5.0e9
    frozen_samples: 25
    noise_std: 420.0
  cylinder_position:              # linear potentiometer: x_c = -63.5 mm at 0 V, +63.5 mm at 10 V (stroke -50..+51.6 mm)
    channel: 2
    range_min_V: 0.0
    range_max_V: 10.0
    bits: 16
    units: m
    gain: 0.0127                  # m/V
    offset: -0.0635               # m at 0 V
    physical_min: -0.055
    physical_max: 0.057
    max_rate: 2.0                 # m/s (the valve's full flow moves the piston at 0.86 m/s)
    frozen_samples: 0             # off: a piston at rest reads constant
    noise_std: 0.5e-6             # m, emulator only
  joint_angle:                    # ankle potentiometer: +-1 rad over +-10 V
    channel: 3
    range_min_V: -10.0
    range_max_V: 10.0
    bits: 16
    units: rad
    gain: 0.1                     # rad/V
    offset: 0.0
    physical_min: -0.65           # plant.joint_angle_limit_rad 0.6 + margin
    physical_max: 0.65
    max_rate: 40.0                # rad/s
    frozen_samples: 0
    noise_std: 2.0e-5             # rad, emulator only
analog_outputs:
  valve:                          # D/A -> servo amplifier input (u of the paper, V)
    channel: 0
    range_min_V: -10.0
    range_max_V: 10.0
    bits: 16
    units: V
    gain: 1.0                     # amplifier input V per D/A V
    offset: 0.0
digital_outputs:
  valve_enable:                   # servo amplifier enable (low: amplifier off, spool spring-centred)
    channel: 0
  pump_enable:                    # power unit enable (low: no supply pressure)
    channel: 1
filter:
  # x_c' and phi' from the position and angle channels by the model-aided alpha-beta filter
  # (lepex_ros/daq/velocity.py). Measured on the emulator, robust, 3 s: 5 Hz 0.75 N, 10 Hz 0.76,
  # 20 Hz 0.74, 40 Hz 0.77; a plain 150 Hz filtered difference: 4.0 N (paper plant: 50 N).
  velocity_bandwidth_hz: 20.0
  # model: the joint model predicts (a joint only the cylinder moves). kinematic: the model-free
  # filter of the sim's wearer scenario (core.sensors.KinematicFilter), for a person moving the
  # ankle; the measurement then carries its x_c'' (effort[1]), which observer and controller use
  # instead of the joint model's (docs/results.md "A wearer").
  velocity_method: model
  kinematic_order: 4              # kinematic: 3 constant acceleration, 4 constant jerk
fault_detection:
  rail_margin_counts: 0
  missed_samples_limit: 0         # the first missed scan is a fault
emulator:
  scenario: robust                # the two-chamber plant of [1/6]
  seed: 11
  start: valve_closed             # at rest at 0 V (316 N): the valve holds 0 V until the first write; held_force: the old start
