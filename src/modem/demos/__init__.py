"""Demonstrations: the on-disk format, readers, sources, validation and views.

- :mod:`modem.demos.format`: ``DemoSet`` / ``DemoEpisode``, ``save_demos``, ``load_demos``
- :mod:`modem.demos.sources`: ``collect(task, n, source, ...)`` (scripted, human, expert, mpc)
- :mod:`modem.demos.readers`: reference-implementation folders and Minari datasets
- :mod:`modem.demos.check`: ``check_file``, ``validate`` against a task
- :mod:`modem.demos.legacy`: restricted unpicklers for the hand_dapg files
"""

from modem.demos.format import DemoEpisode, DemoSet, load_demos, save_demos

__all__ = ["DemoEpisode", "DemoSet", "load_demos", "save_demos"]
