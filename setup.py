"""Build hook: record the git commit a wheel is built from (``gvio/_build_commit.txt``).

Everything else is declared in ``pyproject.toml``; this file only adds that stamp, which
``gvio --version`` prints when the package is not run from a checkout.
"""

import subprocess
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py


class BuildPyWithCommit(build_py):
    def run(self):
        super().run()
        try:
            sha = subprocess.run(
                ["git", "rev-parse", "--short=12", "HEAD"],
                capture_output=True,
                text=True,
                cwd=Path(__file__).resolve().parent,
                timeout=10,
            ).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            sha = ""
        if sha and not self.editable_mode:
            out = Path(self.build_lib) / "gvio" / "_build_commit.txt"
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(sha + "\n")


setup(cmdclass={"build_py": BuildPyWithCommit})
