"""One place per method: a ``ReductionMethod`` subclass registers itself with its name, its
published defaults and the options it reads. The built-in methods are the modules of
``pagtm/merging/methods/``; a method from another package registers through the entry point
group ``pagtm.methods`` (``name = "package.module:Class"`` in its ``pyproject.toml``), and then
runs in ``pagtm.apply`` and in every command. The registry is read at call time, so a method
registered after ``import pagtm`` is seen too."""

from __future__ import annotations

import importlib
import pkgutil
import warnings
from importlib.metadata import entry_points

ENTRY_POINT_GROUP = "pagtm.methods"
_REGISTRY: dict[str, type] = {}
_loaded = False


class PluginWarning(UserWarning):
    """A ``pagtm.methods`` entry point that could not be loaded (the other methods still run)."""


def register(cls: type) -> type:
    """Class decorator: make ``cls.name`` a method of ``pagtm.apply``."""
    if cls.name in _REGISTRY and _REGISTRY[cls.name] is not cls:
        raise ValueError(f"a reduction method named {cls.name!r} is already registered")
    _REGISTRY[cls.name] = cls
    return cls


def _load() -> None:
    global _loaded
    if _loaded:
        return
    from . import methods

    _loaded = True  # before the plugins: one that imports pagtm.merging does not recurse
    for info in sorted(pkgutil.iter_modules(methods.__path__), key=lambda i: i.name):
        importlib.import_module(f"{methods.__name__}.{info.name}")
    for ep in sorted(entry_points(group=ENTRY_POINT_GROUP), key=lambda e: e.name):
        try:
            obj = ep.load()
        except Exception as exc:  # a broken plugin is named, never hides the others
            warnings.warn(f"entry point {ep.name} = {ep.value} ({ENTRY_POINT_GROUP}) could not be loaded: "
                          f"{type(exc).__name__}: {exc}", PluginWarning, stacklevel=3)
            continue
        if isinstance(obj, type) and obj.__dict__.get("name") and _REGISTRY.get(obj.name) is not obj:
            register(obj)  # a class that did not use @register itself


def names() -> tuple[str, ...]:
    """Registered method names, ordered by each class's ``order`` (then registration)."""
    _load()
    ranked = sorted(enumerate(_REGISTRY.values()), key=lambda ic: (ic[1].order, ic[0]))
    return tuple(cls.name for _, cls in ranked)


def method_class(name: str) -> type:
    """The class of a registered method, or a ValueError listing the known ones."""
    cls = _REGISTRY.get(name)  # the common case stays a dict lookup (traceable by torch.compile)
    if cls is not None:
        return cls
    _load()
    if name not in _REGISTRY:
        raise ValueError(f"unknown method {name!r}; choose one of: {', '.join(names())}")
    return _REGISTRY[name]
