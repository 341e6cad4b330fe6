"""Reading and writing gvio logs (MCAP, ROS 2 profile, CDR, standard ROS 2 message types).

The format is specified in docs/log-format.md. ``LogWriter`` writes it, ``open_log`` /
``LogReader`` read it (and ROS 2 bag directories) into ``estimator.types`` measurements.
"""

from gvio.app.logio.reader import LogReader, LogSummary, ReaderSettings, open_log
from gvio.app.logio.writer import LogWriter

__all__ = ["LogReader", "LogSummary", "LogWriter", "ReaderSettings", "open_log"]
