"""Build step of sb3-vsmbrl (setup.cfg ``cmdclass``), in the sdist only: ship the RL Zoo start-up hook.

The hook is the top-level module ``_sb3_vsmbrl_zoo_hook`` (setup.cfg ``py_modules``) plus the two start-up files
of :data:`STARTUP_FILES`, which must sit at the top of site-packages, where package data cannot go. ``build_py``
writes them to the top of the build tree (regular installs and wheels), or straight into the editable wheel for
``pip install -e`` (whose build tree setuptools throws away). Both files name the same function:

- ``sb3_vsmbrl_zoo_hook.start`` is an entry point file (PEP 829). Python >= 3.15 calls the entry point and, since
  the ``.pth`` file has the same name, skips the ``.pth`` file's import line; older Pythons ignore ``.start`` files.
- ``sb3_vsmbrl_zoo_hook.pth`` holds the import line that Python < 3.15 runs. The name sorts after setuptools'
  ``__editable__.*.pth``, whose finder must be in place before an editable install's hook module can be imported.
  It can go once ``python_requires`` starts at 3.15 (Python 3.18 ignores import lines in ``.pth`` files).
"""

from __future__ import annotations

import os

from setuptools.command.build_py import build_py as _build_py

HOOK_MODULE = "_sb3_vsmbrl_zoo_hook"
#: File name (at the top of site-packages) -> content.
STARTUP_FILES = {
    "sb3_vsmbrl_zoo_hook.pth": f"import {HOOK_MODULE}; {HOOK_MODULE}.install()\n",
    "sb3_vsmbrl_zoo_hook.start": f"{HOOK_MODULE}:install\n",
}


class BuildPy(_build_py):
    """setuptools' ``build_py`` that also writes :data:`STARTUP_FILES`."""

    def run(self) -> None:
        super().run()
        if getattr(self, "editable_mode", False):
            # setuptools' editable_wheel points `install` at the unpacked editable wheel, which it zips up whole.
            target_dir = self.get_finalized_command("install").install_lib
        else:
            target_dir = self.build_lib
        os.makedirs(target_dir, exist_ok=True)
        for name, content in STARTUP_FILES.items():
            with open(os.path.join(target_dir, name), "w", encoding="utf-8") as file:
                file.write(content)

    def get_outputs(self, include_bytecode: bool = True) -> list[str]:
        return [*super().get_outputs(include_bytecode), *(os.path.join(self.build_lib, name) for name in STARTUP_FILES)]
