"""``python -m sb3_vsmbrl.train ARGS`` (or ``sb3-vsmbrl-train ARGS``): the RL Zoo's train script with VSMBRL registered.

It takes the zoo's arguments and works without the start-up hook (for instance where an install tool skipped the
hook's start-up files). The default YAML follows the one rule of :mod:`sb3_vsmbrl.zoo`: the packaged ``vsmbrl.yml``
for ``--algo vsmbrl``, the zoo's own files otherwise; the model-free baseline of the paper's setup is
``--algo sac -conf`` with the packaged ``sac.yml`` (``python -m sb3_vsmbrl.zoo hyperparams sac`` prints its path).
"""

from __future__ import annotations

from sb3_vsmbrl.zoo import train as main

__all__ = ["main"]

if __name__ == "__main__":
    main()
