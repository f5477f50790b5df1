"""Class paths ("package.module.QualName", as Hydra's ``_target_``) of the components a checkpoint records."""

from __future__ import annotations

import importlib
from types import ModuleType


def class_path(cls: type) -> str:
    """The import path of a class: its module and qualified name, joined by dots."""
    return f"{cls.__module__}.{cls.__qualname__}"


def is_class_path(path: object) -> bool:
    """A dotted path of at least two identifiers ("module.Class")."""
    parts = path.split(".") if isinstance(path, str) else []
    return len(parts) >= 2 and all(p.isidentifier() for p in parts)


def import_class(path: str) -> object:
    """The object a dotted path names, importing the modules on the way (as Python's own import would).

    The first part is imported as a module; each further part is an attribute of what precedes it or, when
    that is a package without such an attribute, its submodule. So a class nested in another resolves too.

    Raises:
        ImportError: naming the module that is missing or failed to import (its own error attached), or the
            module or class that lacks the next part.
    """
    parts = path.split(".")
    obj: object = _import_module(parts[0])
    for i, part in enumerate(parts[1:], start=1):
        if hasattr(obj, part):
            obj = getattr(obj, part)
            continue
        where = ".".join(parts[:i])
        if not (isinstance(obj, ModuleType) and hasattr(obj, "__path__")):
            raise ImportError(f"{where} has no attribute {part!r}")
        obj = _import_module(f"{where}.{part}")
    return obj


def _import_module(name: str) -> ModuleType:
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as exc:
        if exc.name != name:  # the module exists, but something it imports does not
            raise ImportError(f"importing module {name!r} failed ({exc})") from exc
        raise ImportError(f"no module named {name!r}: make it importable (run from the folder that holds it, "
                          f"or add that folder to PYTHONPATH)") from exc
    except Exception as exc:  # the module's own code raised (SyntaxError, a failed check, ...)
        raise ImportError(f"importing module {name!r} failed ({type(exc).__name__}: {exc})") from exc
