"""Build hook: record the git commit a distribution is built from (``gvio/_build_commit.txt``).

Everything else is declared in ``pyproject.toml``. The sdist carries the stamp (it has no git),
and the wheel takes it from git or, when built from an sdist, from the sdist's stamp;
``gvio --version`` prints it when the package is not run from a checkout.
"""

import subprocess
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py
from setuptools.command.sdist import sdist

HERE = Path(__file__).resolve().parent
STAMP = Path("gvio") / "_build_commit.txt"


def _commit() -> str:
    try:
        r = subprocess.run(
            ["git", "rev-parse", "--short=12", "HEAD"], capture_output=True, text=True, cwd=HERE, timeout=10
        )
    except (OSError, subprocess.SubprocessError):
        return ""
    if r.returncode == 0 and r.stdout.strip():
        return r.stdout.strip()
    stamp = HERE / STAMP  # building from an sdist
    return stamp.read_text().strip() if stamp.exists() else ""


class BuildPyWithCommit(build_py):
    def run(self):
        super().run()
        sha = _commit()
        if sha and not self.editable_mode:
            out = Path(self.build_lib) / STAMP
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(sha + "\n")


class SdistWithCommit(sdist):
    def make_release_tree(self, base_dir, files):
        super().make_release_tree(base_dir, files)
        sha = _commit()
        if sha:
            (Path(base_dir) / STAMP).write_text(sha + "\n")


setup(cmdclass={"build_py": BuildPyWithCommit, "sdist": SdistWithCommit})
