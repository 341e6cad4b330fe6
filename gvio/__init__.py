"""gvio: camera + IMU + GNSS localisation for land vehicles, with an interactive web viewer.

The distribution installs under this one namespace, so that its parts cannot collide with other
projects' top-level packages:

* ``gvio.estimator``: the pure library (the repository's ``estimator/`` folder);
* ``gvio.app``: the shell, command line, logs, simulation, viewer (``app/``);
* ``gvio.static``: the viewer's assets (``static/``); ``gvio.sample_data``: the bundled sample
  drive (``sample_data/``).

The folders keep their places at the top of the repository; ``pyproject.toml`` maps them under
``gvio`` (``[tool.setuptools.package-dir]``), for the editable install and the wheel alike.
"""

from __future__ import annotations

from gvio._version import __version__, commit

__all__ = ["__version__", "commit"]
