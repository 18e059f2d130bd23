"""Lazy exports of a subpackage (PEP 562), shared by every subpackage ``__init__``.

A subpackage lists its public names and the module of each; a name is imported from its module
on first use, so importing one module of a subpackage does not import the others, and no import
cycle runs through a subpackage's ``__init__``.
"""
from __future__ import annotations

import sys
from importlib import import_module
from typing import Callable

__all__ = ["lazy_exports"]


def lazy_exports(package: str, exports: dict[str, str]
                 ) -> tuple[Callable[[str], object], Callable[[], list[str]], list[str]]:
    """``(__getattr__, __dir__, __all__)`` for the package named ``package``.

    ``exports`` maps each public name to the submodule that defines it, relative to the package
    (e.g. ``{"TerminalVelocitySolver": "terminal"}``).  A name once imported is set on the
    package, so later lookups do not come back here.
    """
    names = sorted(exports)

    def __getattr__(name: str) -> object:
        try:
            module = exports[name]
        except KeyError:
            raise AttributeError(f"module {package!r} has no attribute {name!r}") from None
        value = getattr(import_module(f".{module}", package), name)
        setattr(sys.modules[package], name, value)
        return value

    def __dir__() -> list[str]:
        return sorted(set(vars(sys.modules[package])) | set(names))

    return __getattr__, __dir__, names
