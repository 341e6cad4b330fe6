"""gvio application shell: command line, logs, simulation, replay, viewer, API, export."""
from pathlib import Path

#: Repository root when run from a checkout (the project is installed editable, see README).
REPO_ROOT = Path(__file__).resolve().parent.parent
#: The bundled sample drive that every command uses when no log is given.
SAMPLE_LOG = REPO_ROOT / "sample_data" / "sample.mcap"
#: Real recordings beside the project (never copied into it); may be absent.
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"
