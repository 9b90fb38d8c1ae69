"""Load pickles that should hold only numpy arrays and plain containers, without running code.

A pickle can call any importable function while it loads (`__reduce__`). The unpickler here
resolves only the few globals that numpy arrays, dtypes and scalars need (numpy 1.x and 2.x
names) and `collections.OrderedDict`; every other global is refused before it is imported, so
nothing in the file runs. Dicts, lists, tuples, sets, strings and numbers need no globals.
"""

from __future__ import annotations

import collections
import importlib
import pickle
from pathlib import Path
from typing import Any

from data_tools.convert.common import ConvertError
from maven_jax.io import error_text

_NUMPY = {
    ("multiarray", "_reconstruct"),
    ("multiarray", "scalar"),
    ("numeric", "_frombuffer"),
}
_ALLOWED = {
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("_codecs", "encode"),  # protocol-2 pickles store bytes via _codecs.encode(str, "latin1")
    ("collections", "OrderedDict"),
    *((b, n) for b in ("builtins", "__builtin__") for n in ("set", "frozenset")),
    *((f"numpy.core.{m}", n) for m, n in _NUMPY),
    *((f"numpy._core.{m}", n) for m, n in _NUMPY),
}


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file, where: str):
        super().__init__(file)
        self.where = where

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) not in _ALLOWED:
            raise ConvertError(f"{self.where}: pickle: refused global {module}.{name} (only numpy "
                               f"arrays and plain containers are loaded)")
        if module == "collections":
            return collections.OrderedDict
        if module in ("builtins", "__builtin__"):  # protocol 2 pickles sets by calling set()
            return {"set": set, "frozenset": frozenset}[name]
        if module.startswith(("numpy.core.", "numpy._core.")):  # numpy 1.x / 2.x names
            sub = module.rsplit(".", 1)[1]
            try:
                return getattr(importlib.import_module(f"numpy._core.{sub}"), name)
            except ImportError:
                return getattr(importlib.import_module(f"numpy.core.{sub}"), name)
        return getattr(importlib.import_module(module), name)


def load(path: str | Path) -> Any:
    """Unpickle `path` admitting only numpy arrays/dtypes/scalars and plain containers."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            return _RestrictedUnpickler(f, str(path)).load()
    except ConvertError:
        raise
    except (pickle.UnpicklingError, EOFError, OSError, ValueError, TypeError,
            AttributeError) as e:
        raise ConvertError(f"{path}: pickle: cannot load ({error_text(e)})") from None
