"""``lepex foxglove-layout``: the Foxglove layout of one stack in a namespace (ROS-free).

config/foxglove_layout.json names the default namespace's topics (``/lepex/measurement``, ...),
the driver's status (``hydraulic_driver: loop``, hardware id ``sim:paper``) and one user script.
A stack started with ``--namespace left`` publishes ``/left/lepex/...`` and names its statuses
``left/...`` (docs/ros_interfaces.md, "Namespaces"), so that layout shows nothing of it.
:func:`namespaced_layout` rewrites it for one namespace: every ``/lepex/`` topic in a message path
or in the script's source moves under the namespace, the script gets its own name and output topic
(``/foxglove_script/lepex_tracking_error_left``: two layouts, or one app showing both ankles, do
not collide), the diagnostics panels select that stack's statuses, each panel title names it.
"""
from __future__ import annotations

import argparse
import copy
import json
import sys
from pathlib import Path

from ..interfaces import DEFAULT_NAMESPACE, normalize_namespace, status_prefix
from ..shipped import shipped_path

SCRIPT_TOPIC = "/foxglove_script/lepex_tracking_error"
DEFAULT_LAYOUT = "config/foxglove_layout.json"     # shipped_path: the checkout's or the installed one

__all__ = ["namespaced_layout", "script_topic", "register"]


def _tag(ns: str) -> str:
    """A normalized namespace as a name suffix: ``/exo/left`` -> ``exo_left``."""
    return ns[1:].replace("/", "_")


def script_topic(namespace: str) -> str:
    """The user script's output topic for ``namespace`` (Foxglove requires the /foxglove_script/ prefix)."""
    ns = normalize_namespace(namespace)
    return SCRIPT_TOPIC if ns == DEFAULT_NAMESPACE else f"{SCRIPT_TOPIC}_{_tag(ns)}"


def namespaced_layout(layout: dict, namespace: str) -> dict:
    """A copy of ``layout`` (config/foxglove_layout.json's structure) for the stack in ``namespace``;
    the default namespace gives an equal copy. ValueError names a bad namespace."""
    ns = normalize_namespace(namespace)
    out = copy.deepcopy(layout)
    if ns == DEFAULT_NAMESPACE:
        return out
    prefix, output = status_prefix(ns), script_topic(ns)

    def moved(text: str) -> str:
        # the script topic first (it holds no "/lepex/"), then every loop topic of the contract
        return text.replace(SCRIPT_TOPIC, output).replace("/lepex/", f"{ns}/lepex/")

    def walk(value):
        if isinstance(value, str):
            return moved(value)
        if isinstance(value, list):
            return [walk(v) for v in value]
        if isinstance(value, dict):
            return {k: walk(v) for k, v in value.items()}
        return value

    panels = walk(out["configById"])
    for pid, panel in panels.items():
        if "foxglovePanelTitle" in panel:
            panel["foxglovePanelTitle"] = f"{panel['foxglovePanelTitle']} [{ns}]"
        if pid.startswith("DiagnosticSummary!"):
            panel["hardwareIdFilter"] = prefix          # this stack's statuses (hardware ids start with it)
        if pid.startswith("DiagnosticStatusPanel!"):
            for key in ("selectedName", "selectedHardwareId"):
                if panel.get(key):
                    panel[key] = prefix + panel[key]
    out["configById"] = panels
    tag = _tag(ns)
    out["userNodes"] = {f"{key}_{tag}": {**walk(node), "name": f"{node.get('name', key)} {ns}"}
                        for key, node in out.get("userNodes", {}).items()}
    return out


def cmd_foxglove_layout(args: argparse.Namespace) -> int:
    try:
        layout = json.loads(Path(args.layout or shipped_path(DEFAULT_LAYOUT)).read_text())
        out = namespaced_layout(layout, args.namespace)
    except (OSError, json.JSONDecodeError) as exc:
        print(f"lepex foxglove-layout: error: {args.layout or DEFAULT_LAYOUT}: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:
        print(f"lepex foxglove-layout: error: {exc}", file=sys.stderr)
        return 2
    text = json.dumps(out, indent=2) + "\n"
    if args.output == "-":
        sys.stdout.write(text)
    else:
        Path(args.output).write_text(text)
        print(f"lepex foxglove-layout: {args.output}: the layout of namespace {normalize_namespace(args.namespace)} "
              f"(Layouts -> Import from file...)")
    return 0


def register(sub) -> None:
    p = sub.add_parser("foxglove-layout", help="the Foxglove layout for a stack in a namespace",
                       description="Write config/foxglove_layout.json rewritten for the stack of `lepex run "
                                   "--namespace NAME`: its topics /NAME/lepex/..., its statuses NAME/..., a user "
                                   "script of its own (docs/foxglove.md).")
    p.add_argument("--namespace", required=True, metavar="NAME", help="the stack's namespace, e.g. left")
    p.add_argument("--layout", default=None, help=f"the layout to rewrite (default: the shipped {DEFAULT_LAYOUT})")
    p.add_argument("--output", required=True, metavar="PATH", help="where to write it ('-': stdout)")
    p.set_defaults(func=cmd_foxglove_layout)
