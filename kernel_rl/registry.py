"""Classes that declare themselves: one declaration per option.

A base class owns a ``Registry``; each concrete subclass adds itself when it is defined (its
``__init_subclass__`` calls ``add``), under its ``name``. The choices a config accepts, the
messages that list them and the rebuilding of saved objects (``kernel_from_config``) all read
the registry, so a new kernel, step rule or env is one class (plus one YAML file) and nothing
else to edit. A registry that names its home ``package`` imports every module of it before its
first lookup, so an option in a new module there registers with no import line to add. Classes
outside ``kernel_rl`` register under their import path (``mypackage.kernels.RQKernel``), so a
file that names them can be read by a process that has not imported them yet: ``get`` imports
the module, as Hydra's ``_target_`` does. An ``optional`` registry's group may choose nothing:
its ``none`` option (``NONE``: ``critic=none``) builds no object, and ``chosen`` tells it apart.
"""

from __future__ import annotations

import difflib
import importlib
import pkgutil
from typing import Generic, TypeVar

__all__ = ["NONE", "Registry"]

T = TypeVar("T")

#: packages whose classes register under their short name
OWN_PACKAGES = ("kernel_rl", "envs")
#: the option of an optional group that builds nothing
NONE = "none"


class Registry(Generic[T]):
    """Named subclasses of one base, in the order they were defined.

    Args:
        what: the options' kind, as messages name it (``"kernel"``, ``"algorithm"``).
        attribute: the class attribute that holds an option's name.
        package: the package whose modules hold the options (each imported, once, before the
            first lookup), or None.
        optional: whether the group may choose nothing (``NONE``, listed first by ``names``).
    """

    def __init__(
        self, what: str, attribute: str = "name", package: str | None = None,
        optional: bool = False,
    ):  # fmt: skip
        self.what, self.attribute, self.package = what, attribute, package
        self.optional = optional
        self._added: dict[str, type[T]] = {}

    @property
    def _classes(self) -> dict[str, type[T]]:
        """The options, after the home package's modules are imported (once)."""
        if self.package is not None:
            package, self.package = self.package, None  # once, even if an import looks up
            for module in pkgutil.iter_modules(importlib.import_module(package).__path__):
                if not module.name.startswith("_"):
                    importlib.import_module(f"{package}.{module.name}")
        return self._added

    def name_of(self, cls: type) -> str:
        """The name ``cls`` registers under: its own ``attribute`` (``name``) when it sets one,
        else the class name; prefixed by its module when it lives outside the project."""
        short = cls.__dict__.get(self.attribute, cls.__name__)
        if cls.__module__.split(".")[0] in OWN_PACKAGES:
            return short
        return f"{cls.__module__}.{short}"

    def add(self, cls: type[T]) -> type[T]:
        """Register ``cls`` (a redefinition of the same name replaces the older class); private
        helpers (a leading underscore) are not options."""
        if cls.__name__.startswith("_"):
            return cls
        self._added[self.name_of(cls)] = cls
        return cls

    def names(self) -> tuple[str, ...]:
        """Every name a config may choose (``NONE`` first in an optional registry)."""
        return ((NONE,) if self.optional else ()) + tuple(self._classes)

    def chosen(self, name: str) -> bool:
        """Whether ``name`` chooses an option, i.e. is not an optional group's ``NONE`` (whether
        it is a known one is ``get``'s, or validation's, to say: naming the key)."""
        return not (self.optional and name == NONE)

    def __contains__(self, name: object) -> bool:
        return name in self._classes

    def find(self, name: str) -> type[T] | None:
        """The class registered as ``name``, importing the module of a dotted name first; None
        when there is none (or its module does not import)."""
        try:
            return self.get(name)
        except ValueError:
            return None

    def get(self, name: str) -> type[T]:
        """The class registered as ``name``, importing the module of a dotted name first; a
        ValueError naming the known ones and the closest otherwise."""
        if name not in self._classes and "." in name:
            module = name.rsplit(".", 1)[0]
            try:
                importlib.import_module(module)
            except ImportError as err:
                raise ValueError(f"{self.what} {name!r}: cannot import {module}: {err}") from None
        if name not in self._classes:
            close = difflib.get_close_matches(name, list(self._classes), n=3)
            hint = f" (did you mean {', '.join(close)}?)" if close else ""
            known = ", ".join(self._classes)
            raise ValueError(f"unknown {self.what} {name!r}{hint}; known: {known}")
        return self._classes[name]
