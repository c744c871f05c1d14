"""Lazy re-exports: a package's public names, imported from their modules on first use.

A package ``__init__`` names each public name's module once and gets its module
``__getattr__`` and ``__dir__`` from :func:`lazy_exports`, so ``import sensopt.bounds``
costs nothing until ``sensopt.bounds.bound_family`` is read (and then torch is imported).
"""
from __future__ import annotations

import importlib
import sys


def lazy_exports(package: str, exports: dict, subpackages: tuple = ()):
    """``(__getattr__, __dir__)`` for ``package``: ``exports`` maps a public name to the
    module (relative to the package) that defines it; ``subpackages`` are returned as
    modules. A name read once is kept in the package's namespace."""
    names = sorted(set(exports) | set(subpackages))

    def __getattr__(name):
        if name in subpackages:
            return importlib.import_module(f".{name}", package)
        module = exports.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(f".{module}", package), name)
        setattr(sys.modules[package], name, value)
        return value

    def __dir__():
        return names

    return __getattr__, __dir__


__all__ = ["lazy_exports"]
