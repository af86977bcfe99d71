"""Resolving a name from a registry, or a ``module:Class`` path, to a class (services, cueing
algorithms): a lab plugs in its own code without touching ours."""

from __future__ import annotations

import importlib
from typing import TypeVar

T = TypeVar("T")


def load_class(name: str, registry: dict[str, str], base: type[T], what: str) -> type[T]:
    """``registry[name]`` or ``name`` itself as ``module:Class``; the class must derive from ``base``.

    Raises LookupError with a message a person can act on.
    """
    path = registry.get(name, name)
    if ":" not in path:
        known = ", ".join(sorted(registry)) or "none yet"
        raise LookupError(f"no {what} named {name!r} (known: {known}); or give module:Class")
    module_name, _, attr = path.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise LookupError(f"cannot import {module_name!r} for {what} {name!r}: {exc}") from None
    cls = getattr(module, attr, None)
    if not (isinstance(cls, type) and issubclass(cls, base)):
        raise LookupError(f"{path} is not a {base.__name__} subclass")
    return cls
