"""gvio application shell: command line, logs, simulation, replay, viewer, API, export."""

from importlib import resources
from pathlib import Path

#: The bundled sample drive that every command uses when no log is given (package data:
#: ``gvio.sample_data``, the repository's ``sample_data/``).
SAMPLE_LOG = Path(str(resources.files("gvio.sample_data") / "sample.mcap"))
#: The viewer's assets (package data: ``gvio.static``, the repository's ``static/``).
STATIC_DIR = Path(str(resources.files("gvio.static")))
#: Repository root when run from a checkout (editable install); in an installed wheel this is
#: the ``gvio`` package folder, where nothing below it is looked for.
REPO_ROOT = Path(__file__).resolve().parent.parent
#: Real recordings beside a checkout (never copied into it); may be absent.
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"
