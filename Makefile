# lepex_ros developer entry points.
#   make demo   run the paper scenario on the node stack, realtime (sets up .venv first if needed)
#   make test   run the test suite (sets up .venv first if needed)
#   make setup  create/refresh .venv explicitly
#   make clean  remove the venv, colcon trees, caches and demo outputs

SHELL  := /bin/bash
VENV   := .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip
STAMP  := $(VENV)/.stamp

export PYTHONHASHSEED := 0

.PHONY: setup demo test clean

setup: $(STAMP)

# Re-run the install only when the dependency/packaging files change.
#
# Editable install note: setup.cfg's [develop] script_dir / [install]
# install_scripts put executables into $base/lib/lepex_ros, which is what
# `colcon build` + `ros2 run` need. They do not get in the way of pip:
# `pip install -e .` goes through setuptools' PEP 660 editable wheel, and pip
# itself writes the console scripts into .venv/bin (only the legacy
# `setup.py develop` path honours [develop] script_dir), so .venv/bin/lepex
# exists after this step.
$(STAMP): requirements.txt setup.py setup.cfg package.xml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PIP) install --upgrade pip
	$(PIP) install -r requirements.txt
	$(PIP) install -e .
	test -x $(VENV)/bin/lepex
	touch $@

# The main job: the paper scenario on the ROS 2 node stack, realtime at 1 kHz, 10 s: the four loop nodes
# stepped by the loop manager in one process (lepex_loop; one process per node misses the 1 ms budget
# on this machine: docs/BENCHMARKS.md), the recorder in its own,
# recorded under bags/, summary table printed, figures written.
demo: $(STAMP)
	rm -rf bags/demo_run bags/demo_run_logs bags/demo_figures
	$(VENV)/bin/lepex run --config config/paper_rig.yaml --scenario paper --mode realtime --in-process \
		--duration 10 --record bags/demo_run --json bags/demo_run.json --plot bags/demo_figures

test: $(STAMP)
	$(PY) -m pytest -q --timeout=600 test/

clean:
	rm -rf $(VENV) build install log .pytest_cache .hypothesis *.egg-info
	rm -rf bags/demo_*
	find . -name __pycache__ -type d -prune -exec rm -rf {} +
