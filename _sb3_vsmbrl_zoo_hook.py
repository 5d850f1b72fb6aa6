"""Start-up hook of sb3-vsmbrl: ``python -m rl_zoo3.train --algo vsmbrl ...`` (and ``rl_zoo3.enjoy``) work as is.

rl_zoo3 has no plugin mechanism and builds its ``--algo`` choices before it would import anything of ours. Two
start-up files in site-packages (``_sb3_vsmbrl_build.py`` writes them) call :func:`install` at interpreter start:
``sb3_vsmbrl_zoo_hook.start`` on Python >= 3.15 (PEP 829), ``sb3_vsmbrl_zoo_hook.pth`` before. It puts one finder
first on ``sys.meta_path``; when ``rl_zoo3`` is first imported, the finder lets it load with its own loader, then
calls :func:`sb3_vsmbrl.zoo.register` and steps aside.

Every Python process in the environment runs this module, so it imports nothing (``os`` and ``sys`` are loaded
before site-packages is processed; annotations are strings). ``SB3_VSMBRL_NO_ZOO_HOOK=1`` switches it off.
"""

import os
import sys

TYPE_CHECKING = False
if TYPE_CHECKING:
    from collections.abc import Sequence
    from importlib.abc import Loader
    from importlib.machinery import ModuleSpec
    from types import ModuleType

TARGET = "rl_zoo3"
DISABLE = "SB3_VSMBRL_NO_ZOO_HOOK"


class _RegisterAfterLoad:
    """Loader that runs the real loader of ``rl_zoo3``, then registers VSMBRL with the zoo."""

    def __init__(self, loader: "Loader") -> None:
        self.loader = loader

    def create_module(self, spec: "ModuleSpec") -> "ModuleType | None":
        return self.loader.create_module(spec)

    def exec_module(self, module: "ModuleType") -> None:
        self.loader.exec_module(module)
        # Give the module its real loader back, so nothing downstream can tell it was hooked.
        module.__loader__ = self.loader
        if module.__spec__ is not None:
            module.__spec__.loader = self.loader
        try:
            import sb3_vsmbrl.zoo

            sb3_vsmbrl.zoo.register()
        except Exception as error:  # the zoo must keep working for its own algorithms whatever happens here
            import warnings

            warnings.warn(
                f"sb3_vsmbrl could not register with the RL Zoo ({error!r}); use `python -m sb3_vsmbrl.train`",
                stacklevel=2,
            )


class ZooHook:
    """``sys.meta_path`` finder that finds nothing itself: it wraps the loader that the other finders give ``rl_zoo3``."""

    def find_spec(
        self, fullname: str, path: "Sequence[str] | None" = None, target: "ModuleType | None" = None
    ) -> "ModuleSpec | None":
        if fullname != TARGET:
            return None
        # One shot: from here on the import system runs exactly as without the hook.
        sys.meta_path.remove(self)
        for finder in sys.meta_path:
            find_spec = getattr(finder, "find_spec", None)
            spec = find_spec(fullname, path, target) if find_spec is not None else None
            if spec is not None:
                if spec.loader is not None and hasattr(spec.loader, "exec_module"):
                    spec.loader = _RegisterAfterLoad(spec.loader)
                return spec
        return None


def install() -> None:
    """The start-up entry point: put the finder first on ``sys.meta_path`` (once; never after ``rl_zoo3`` is loaded)."""
    if os.environ.get(DISABLE) or TARGET in sys.modules:
        return
    if not any(isinstance(finder, ZooHook) for finder in sys.meta_path):
        sys.meta_path.insert(0, ZooHook())
