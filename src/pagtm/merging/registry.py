"""One place per method: a ``ReductionMethod`` subclass registers itself with its name, its
published defaults and the options it reads. Adding a method is one new module that uses
``@register`` and is listed in ``_BUILTIN`` (plus its tests)."""

from __future__ import annotations

import importlib

_REGISTRY: dict[str, type] = {}
_BUILTIN = ("tome", "tofu", "pagtm")  # modules of this package, imported in this order


def register(cls: type) -> type:
    """Class decorator: make ``cls.name`` a method of ``pagtm.apply``."""
    if cls.name in _REGISTRY and _REGISTRY[cls.name] is not cls:
        raise ValueError(f"a reduction method named {cls.name!r} is already registered")
    _REGISTRY[cls.name] = cls
    return cls


def _load() -> None:
    for module in _BUILTIN:
        importlib.import_module(f"{__package__}.{module}")


def names() -> tuple[str, ...]:
    """Registered method names, in registration order."""
    _load()
    return tuple(_REGISTRY)


def method_class(name: str) -> type:
    """The class of a registered method, or a ValueError listing the known ones."""
    cls = _REGISTRY.get(name)  # the common case stays a dict lookup (traceable by torch.compile)
    if cls is not None:
        return cls
    _load()
    if name not in _REGISTRY:
        raise ValueError(f"unknown method {name!r}; choose one of: {', '.join(_REGISTRY)}")
    return _REGISTRY[name]
