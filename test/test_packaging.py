"""The package declares what it imports: package.xml (rosdep keys) and setup.py (pip ranges).

Every import of ``lepex_ros/`` and ``launch/`` (found with ``ast``, lazy imports inside functions
included) maps to an ``exec_depend``, every import of ``test/`` to an exec or ``test_depend``, every
declared key is used, and setup.py's ``install_requires`` covers the non-ROS imports with ranges
that the pins of requirements.txt satisfy. A full install (``rosdep install``) then has every
module the nodes import.
"""
import ast
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
from packaging.requirements import Requirement

# import name -> rosdep key (ros/rosdistro rosdep/python.yaml, or rosdep/lepex.yaml for mcap, foxglove)
ROSDEP_KEYS = {
    "rclpy": "rclpy", "rcl_interfaces": "rcl_interfaces", "builtin_interfaces": "builtin_interfaces",
    "sensor_msgs": "sensor_msgs", "trajectory_msgs": "trajectory_msgs", "diagnostic_msgs": "diagnostic_msgs",
    "std_srvs": "std_srvs", "lifecycle_msgs": "lifecycle_msgs", "rosgraph_msgs": "rosgraph_msgs",
    "ament_index_python": "ament_index_python", "launch": "launch", "launch_ros": "launch_ros",
    "numpy": "python3-numpy", "scipy": "python3-scipy", "yaml": "python3-yaml",
    "matplotlib": "python3-matplotlib", "tqdm": "python3-tqdm", "rosbags": "python3-rosbags-pip",
    "mcap": "python3-mcap-pip",
    "foxglove": "python3-foxglove-sdk-pip", "websockets": "python3-websockets",
    "distributed": "python3-dask-distributed-pip",
    "pytest": "python3-pytest", "hypothesis": "python3-hypothesis",
}
# import name -> distribution name on PyPI, for the non-ROS imports of the package
PIP_NAMES = {"numpy": "numpy", "scipy": "scipy", "yaml": "PyYAML", "matplotlib": "matplotlib", "tqdm": "tqdm",
             "rosbags": "rosbags", "mcap": "mcap", "foxglove": "foxglove-sdk", "websockets": "websockets",
             "distributed": "distributed"}
ROS_MODULES = {k for k, v in ROSDEP_KEYS.items() if not v.startswith("python3-")}
# imported inside a try whose ImportError is handled: not a dependency
OPTIONAL = {"pandas": "RunData.to_dataframe (lepex_ros/analysis/bagdata.py) only"}
# a test_depend that is a pytest plugin, never imported: what uses it
PLUGINS = {"python3-pytest-timeout": "Makefile `pytest --timeout=600`"}
LOCAL = {"lepex_ros"}   # plus every module of the folder read (a test importing another test's helpers)


def imports_of(root: Path) -> dict[str, set[str]]:
    """Top-level module name -> files importing it (absolute imports, ``__import__("x")`` too)."""
    found: dict[str, set[str]] = {}
    local = LOCAL | {p.stem for p in root.rglob("*.py")}
    for path in sorted(root.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            elif (isinstance(node, ast.Call) and getattr(node.func, "id", None) == "__import__" and node.args
                  and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
                names = [node.args[0].value]
            for name in names:
                top = name.split(".")[0]
                if top not in sys.stdlib_module_names and top not in local:
                    found.setdefault(top, set()).add(str(path.relative_to(root.parent)))
    return found


@pytest.fixture(scope="module")
def declared(repo_root):
    xml = ET.parse(repo_root / "package.xml").getroot()
    return ({e.text.strip() for e in xml.findall("exec_depend")}, {e.text.strip() for e in xml.findall("test_depend")})


def test_every_import_of_the_package_is_an_exec_depend_and_every_exec_depend_is_imported(repo_root, declared):
    exec_keys, _ = declared
    used = {}
    for folder in ("lepex_ros", "launch"):
        for mod, files in imports_of(repo_root / folder).items():
            used.setdefault(mod, set()).update(files)
    unknown = {m: sorted(f) for m, f in used.items() if m not in ROSDEP_KEYS and m not in OPTIONAL}
    assert not unknown, f"imports with no rosdep key in this test's table (add key and exec_depend): {unknown}"
    missing = {ROSDEP_KEYS[m]: sorted(f)[:3] for m, f in used.items() if m in ROSDEP_KEYS and ROSDEP_KEYS[m] not in exec_keys}
    assert not missing, f"package.xml lacks exec_depend for: {missing}"
    unused = exec_keys - {ROSDEP_KEYS[m] for m in used if m in ROSDEP_KEYS}
    assert not unused, f"package.xml declares exec_depend nothing imports: {sorted(unused)}"


def test_every_import_of_the_tests_is_declared(repo_root, declared):
    exec_keys, test_keys = declared
    used = imports_of(repo_root / "test")
    used.pop("packaging", None)      # this file's own helper: part of pip/setuptools wherever tests run
    unknown = {m: sorted(f)[:3] for m, f in used.items() if m not in ROSDEP_KEYS and m not in OPTIONAL}
    assert not unknown, f"test imports with no rosdep key: {unknown}"
    missing = {ROSDEP_KEYS[m] for m in used if m in ROSDEP_KEYS} - exec_keys - test_keys
    assert not missing, f"package.xml lacks test_depend for: {sorted(missing)}"
    assert set(PLUGINS) <= test_keys
    unused = test_keys - {ROSDEP_KEYS[m] for m in used if m in ROSDEP_KEYS} - set(PLUGINS)
    assert not unused, f"package.xml declares test_depend nothing uses: {sorted(unused)}"


def test_custom_rosdep_keys_are_defined_in_the_repo(repo_root, declared):
    import yaml

    exec_keys, _ = declared
    custom = yaml.safe_load((repo_root / "rosdep" / "lepex.yaml").read_text())
    assert "python3-mcap-pip" in exec_keys and custom["python3-mcap-pip"]["ubuntu"]["pip"]["packages"] == ["mcap"]
    assert (custom["python3-foxglove-sdk-pip"]["ubuntu"]["pip"]["packages"] == ["foxglove-sdk"]
            and "python3-foxglove-sdk-pip" in exec_keys)


def _install_requires(repo_root: Path) -> list[Requirement]:
    tree = ast.parse((repo_root / "setup.py").read_text())
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "INSTALL_REQUIRES" for t in node.targets):
            return [Requirement(r) for r in ast.literal_eval(node.value)]
    raise AssertionError("setup.py has no INSTALL_REQUIRES list")


def _pins(repo_root: Path) -> dict[str, str]:
    pins = {}
    for line in (repo_root / "requirements.txt").read_text().splitlines():
        line = line.split("#")[0].strip()
        if "==" in line:
            name, version = line.split("==")
            pins[name.strip().lower()] = version.strip()
    return pins


def test_install_requires_covers_the_non_ros_imports_with_ranges_the_pins_satisfy(repo_root):
    reqs = {r.name.lower(): r for r in _install_requires(repo_root)}
    pins = _pins(repo_root)
    used = set(imports_of(repo_root / "lepex_ros")) - ROS_MODULES - set(OPTIONAL)
    needed = {PIP_NAMES[m].lower() for m in used}
    assert needed == set(reqs), f"install_requires {sorted(reqs)} vs imports {sorted(needed)}"
    for name, req in reqs.items():
        assert name in pins, f"{name} has a range in setup.py but no pin in requirements.txt"
        assert req.specifier and req.specifier.contains(pins[name]), \
            f"requirements.txt pins {name}=={pins[name]}, outside setup.py's range {req.specifier or '(none)'}"
