"""Helpers of an rclpy lifecycle node (the driver's): its state name, a guarded ``~/change_state``, autostart."""
from __future__ import annotations

from lifecycle_msgs.srv import ChangeState
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn

__all__ = ["state_label", "guard_change_state_service", "autostart"]


def state_label(node: LifecycleNode) -> str:
    """``"unconfigured"``, ``"inactive"``, ``"active"``, ... (``"unknown"`` before the state machine exists)."""
    sm = getattr(node, "_state_machine", None)
    return sm.current_state[1] if sm is not None else "unknown"


def guard_change_state_service(node: LifecycleNode) -> None:
    """An invalid transition requested over ``~/change_state`` makes rclpy 7.1 raise RCLError out of
    the service callback, i.e. out of ``executor.spin`` (it would kill the node): answer
    ``success=False`` instead."""
    srv = getattr(node, "_service_change_state", None)
    if srv is None:
        return
    inner = srv.callback

    def change_state(req: ChangeState.Request, resp: ChangeState.Response):
        try:
            return inner(req, resp)
        except _rclpy.RCLError as exc:
            node.get_logger().warning(f"transition {req.transition.id} {req.transition.label!r} refused in state "
                                      f"{state_label(node)}: {exc}")
            resp.success = False
            return resp

    srv.callback = change_state


def autostart(node: LifecycleNode) -> bool:
    """Configure and activate ``node``; False (logged) if either fails."""
    for name, trigger in (("configure", node.trigger_configure), ("activate", node.trigger_activate)):
        try:
            ok = trigger() == TransitionCallbackReturn.SUCCESS
        except _rclpy.RCLError as exc:
            node.get_logger().error(f"autostart: {name} not possible in state {state_label(node)}: {exc}")
            return False
        if not ok:
            node.get_logger().error(f"autostart: {name} failed (state {state_label(node)})")
            return False
    return True
