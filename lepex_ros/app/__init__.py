"""The application layer: the ``lepex`` commands and the orchestration of processes.

- :mod:`.cli`: the ``lepex`` parser and ``sim`` / ``run`` / ``params`` / ``rig-emulator``;
- :mod:`.analyze`: ``lepex analyze`` / ``lepex export`` (the metrics themselves: :mod:`lepex_ros.analysis`);
- :mod:`.run`: starting, watching and stopping the node processes of ``lepex run``;
- :mod:`.launch_spec`: which processes, parameters and priorities a run has (also what launch/ reads);
- :mod:`.replay`, :mod:`.sweep`, :mod:`.campaign`, :mod:`.soak`: ``lepex replay|sweep|campaign|soak``;
- :mod:`.bench`: ``lepex bench`` and the developer benchmarks (``python -m lepex_ros.app.bench.plant``, ...);
- :mod:`.plots`: the figures.

Nothing below ``lepex_ros.app`` imports from it: core, analysis, bag, ros and nodes stand alone.
"""
