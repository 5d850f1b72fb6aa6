"""Copies of weights kept for the hot paths, rebuilt only when a weight changed: the ensemble's elite layers with
the normalisers folded in (:mod:`sb3_vsmbrl.dynamics.ensemble`) and the planner's stacked actor and critic layers
(:mod:`sb3_vsmbrl.vsmbrl.nets`) are both a :class:`VersionCache`.
"""

from __future__ import annotations

import weakref
from collections.abc import Callable, Iterable
from typing import Any, Generic, TypeVar

import torch as th

T = TypeVar("T")


class VersionCache(Generic[T]):
    """A value derived from tensors, rebuilt when any of them was written in place since it was built, or is another
    tensor than it was (a parameter replaced by ``load_state_dict(..., assign=True)`` or by assignment).

    Tensor version counters move on ordinary in-place writes (``load_state_dict``, ``copy_``, Polyak updates, the
    for-loop and foreach optimizers). Adam's fused kernel writes without moving them: give the cache the optimizer
    that owns the tensors and its steps count too (a post-step hook), or call :meth:`invalidate` after such writes.

    The tensors and the builder are passed to every :meth:`get`, so the cache keeps no reference to its owner's
    tensors (weak ones only, to tell a replaced tensor from its predecessor); a pickled or deep-copied cache builds
    its value again on first use.

    :param optimizer: an optimizer whose every step invalidates the value; None counts version counters only
    """

    def __init__(self, optimizer: th.optim.Optimizer | None = None) -> None:
        self.steps = 0
        self._hook = optimizer.register_step_post_hook(self._count_step) if optimizer is not None else None
        self._key: tuple[int, ...] | None = None
        self._refs: tuple[weakref.ref[th.Tensor], ...] = ()
        self._value: T | None = None

    def __getstate__(self) -> dict[str, Any]:
        # Weak references neither pickle nor follow a deep copy to the copied tensors (``copy.deepcopy`` and
        # ``pickle`` both come through here): the copy builds its value anew.
        return {**self.__dict__, "_key": None, "_refs": (), "_value": None}

    def _count_step(self, *_: Any) -> None:
        self.steps += 1

    def get(self, tensors: Iterable[th.Tensor], build: Callable[[], T]) -> T:
        """The value ``build()`` returned, built again if one of ``tensors`` (the same ones, in the same order, as
        the owner holds them now) was written since or replaced by another tensor. ``build`` runs outside inference
        mode and without autograd, so the value can be built during an inference-mode ``predict`` and still serve
        training."""
        tensors = tuple(tensors)
        key = (self.steps, *(t._version for t in tensors))
        refs = self._refs
        # An equal key has as many versions as there are refs.
        if key != self._key or any(r() is not t for r, t in zip(refs, tensors, strict=True)):
            with th.inference_mode(False), th.no_grad():
                self._value = build()
            self._key, self._refs = key, tuple(weakref.ref(t) for t in tensors)
        return self._value  # type: ignore[return-value]

    def invalidate(self) -> None:
        """Build the value again at the next :meth:`get` (after writes that move no version counter)."""
        self._key, self._refs = None, ()

    def close(self) -> None:
        """Stop counting the optimizer's steps (the owner replaced its networks or the optimizer)."""
        if self._hook is not None:
            self._hook.remove()
            self._hook = None
