"""Helpers the topic-level tests share (imported as a sibling module: test/ has no __init__.py)."""
import time
from pathlib import Path

import pytest
import rclpy
from rclpy.context import Context
from rclpy.node import Node

PROBE_S = 0.4


def free_domain(candidates) -> str:
    """The first domain of ``candidates`` where no other node shows up (other sessions on this host
    may run ROS tests at the same time; localhost discovery must be set before the call)."""
    busy = {}
    for domain in candidates:
        ctx = Context()
        rclpy.init(context=ctx, domain_id=domain)
        try:
            node = Node("lepex_domain_probe", context=ctx)
            time.sleep(PROBE_S)
            others = [n for n, _ in node.get_node_names_and_namespaces() if n != "lepex_domain_probe"]
            node.destroy_node()
        finally:
            rclpy.shutdown(context=ctx)
        if not others:
            return str(domain)
        busy[domain] = others
    pytest.skip(f"every ROS domain in {candidates} is in use: {busy}")


def diagnostics_keys(bag) -> dict[str, set[str]]:
    """Status name -> every key its /diagnostics statuses carried in ``bag`` (a rosbag2 MCAP folder)."""
    from diagnostic_msgs.msg import DiagnosticArray
    from mcap.reader import make_reader
    from rclpy.serialization import deserialize_message

    keys: dict[str, set[str]] = {}
    for path in sorted(Path(bag).glob("*.mcap")):
        with open(path, "rb") as f:
            for _schema, channel, message in make_reader(f).iter_messages(topics=["/diagnostics"]):
                for st in deserialize_message(message.data, DiagnosticArray).status:
                    keys.setdefault(st.name, set()).update(kv.key for kv in st.values)
    return keys
