"""ROS-free components of the loop nodes, in the manner of ros2_control's controllers.

A component holds a node's whole per-sample policy (input checks, latches, restarts, status) and
nothing of ROS: ``configure(...)`` (re)builds it from the schema config and the node's parameters
(``ValueError`` for values it cannot use), ``step(stamp, input)`` (or one method per input topic)
handles one sample and says what to publish, ``reset(...)`` is the node's ``~/reset`` service,
``status()`` its /diagnostics ``(level, message, values)``. The node around it only declares
parameters, decodes, parses, encodes, publishes and logs, so the policy can be tested by stepping
the component by hand.

- :mod:`lepex_ros.core.components.observer`: ``ObserverComponent``, the ``rbf_observer`` node.
- :mod:`lepex_ros.core.components.controller`: ``ControllerComponent``, the ``force_controller`` node.
- :mod:`lepex_ros.core.components.driver`: ``DriverComponent``, the ``hydraulic_driver`` node.
- :mod:`lepex_ros.core.components.reference`: the ``force_reference`` node's profile limits and
  preview shaping (functions stepped with explicit stamps; "now" and the timer stay in the node).

Import the component from its module; this package imports nothing, so one component's module
never loads (or breaks) another's.
"""
