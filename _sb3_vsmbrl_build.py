"""Build step (setup.cfg ``cmdclass``), never imported at run time: ship the zoo startup hook's ``.pth`` file.

A ``.pth`` file only runs from the top of site-packages, where package data cannot go, so ``build_py`` writes
:data:`PTH_FILE` to the top of the build tree (regular installs and wheels), or straight into the editable wheel
for ``pip install -e`` (whose build tree setuptools throws away). The line it holds imports
``_sb3_vsmbrl_zoo_hook``, a top-level module of this distribution (setup.cfg ``py_modules``).
"""

from __future__ import annotations

import os

from setuptools.command.build_py import build_py as _build_py

# Sorts after setuptools' "__editable__.*.pth", whose finder must be in place before an editable install's hook
# module can be imported.
PTH_FILE = "sb3_vsmbrl_zoo_hook.pth"
PTH_LINE = "import _sb3_vsmbrl_zoo_hook; _sb3_vsmbrl_zoo_hook.install()\n"


class BuildPy(_build_py):
    """setuptools' ``build_py`` that also writes :data:`PTH_FILE`."""

    def run(self) -> None:
        super().run()
        if getattr(self, "editable_mode", False):
            # setuptools' editable_wheel points `install` at the unpacked editable wheel, which it zips up whole.
            target_dir = self.get_finalized_command("install").install_lib
        else:
            target_dir = self.build_lib
        os.makedirs(target_dir, exist_ok=True)
        with open(os.path.join(target_dir, PTH_FILE), "w", encoding="utf-8") as pth:
            pth.write(PTH_LINE)

    def get_outputs(self, include_bytecode: bool = True) -> list[str]:
        return [*super().get_outputs(include_bytecode), os.path.join(self.build_lib, PTH_FILE)]
