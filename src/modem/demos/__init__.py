"""Demonstrations: the on-disk format, readers, sources, validation and views.

- :mod:`modem.demos.episodes`: ``DemoEpisode`` / ``DemoSet``, the types every module shares
- :mod:`modem.demos.format`: ``save_demos``, ``load_demos`` (our HDF5 format)
- :mod:`modem.demos.validate`: ``validate`` / ``find_problems`` against a task
- :mod:`modem.demos.safety`: size checks on untrusted files before anything is allocated
- :mod:`modem.demos.recording`: ``EpisodeRecorder``, ``rollout``, ``replay_recorded``
- :mod:`modem.demos.sources`: ``collect(task, n, source, ...)`` (scripted, human, expert, mpc)
- :mod:`modem.demos.readers`: reference-implementation folders and Minari datasets
- :mod:`modem.demos.lerobot`: LeRobotDataset folders (v3.0, v2.1), read
- :mod:`modem.demos.lerobot_export`: a demo set written as a LeRobotDataset v3.0 folder
- :mod:`modem.demos.inputs`: ``read_any``: a demo file, LeRobot or reference folder or Minari id
- :mod:`modem.demos.check`: ``check_file``
- :mod:`modem.demos.legacy`: restricted unpicklers for the hand_dapg files

Imports among these modules form no cycle (issue 12; tests/test_demos_imports.py).
"""

from modem.demos.episodes import DemoEpisode, DemoSet
from modem.demos.format import load_demos, save_demos

__all__ = ["DemoEpisode", "DemoSet", "load_demos", "save_demos"]
