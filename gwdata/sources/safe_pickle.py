"""An allow-list unpickler for downloaded dataset pickles (OpenScene / NAVSIM logs).

``pickle.load`` on a downloaded file runs whatever callables the file names, so it is never used on raw data.
:func:`load_pickle` resolves only the globals needed to rebuild builtin containers and scalars and numpy
arrays, dtypes and scalars; any other global raises :class:`BadInput` naming the file and the global.

Allowed globals (and why):

- ``builtins``: set, frozenset, complex, bytearray (protocol 2/3 pickles name these) and the plain types
  int, float, bool, str, bytes, list, tuple, dict (they have their own opcodes, but reduce-based writers may
  name them; calling them builds data, nothing else).
- ``collections.OrderedDict``: a plain dict subclass some writers emit.
- ``_codecs.encode``: protocol 2 pickles encode ``bytes`` as ``_codecs.encode(str, 'latin1')``.
- numpy: ``ndarray``, ``dtype`` (a BUILD may restore only a plain dtype's own state, see
  :func:`_check_dtype_state`, and only arrays and dtypes may be BUILD targets at all), ``core.multiarray._reconstruct`` (array rebuild), ``core.multiarray.scalar``
  (numpy scalars) and ``core.numeric._frombuffer`` (protocol-5 arrays); numpy 2 writes the same names under
  ``numpy._core``, which are mapped onto this numpy's modules.
"""

from __future__ import annotations

import collections
import importlib
import io
import pickle

import numpy as np

from ..errors import BadInput
from .base import read_bytes

# Python 2 module names that protocol < 3 pickles use.
_PY2_MODULES = {"__builtin__": "builtins", "copy_reg": "copyreg"}

_BUILTINS = {"set", "frozenset", "complex", "bytearray", "int", "float", "bool", "str", "bytes", "list",
             "tuple", "dict"}
_NUMPY_CORE = {("multiarray", "_reconstruct"), ("multiarray", "scalar"), ("numeric", "_frombuffer")}


def _numpy_core_attr(submodule: str, name: str):
    """numpy.core.<submodule>.<name> or numpy._core.<submodule>.<name>, whichever this numpy provides."""
    for base in ("numpy._core", "numpy.core"):
        try:
            return getattr(importlib.import_module(f"{base}.{submodule}"), name)
        except (ImportError, AttributeError):
            continue
    raise AttributeError(f"numpy has no {submodule}.{name}")


def _resolve(module: str, name: str):
    """The object for an allowed global, or None when (module, name) is not on the allow-list."""
    module = _PY2_MODULES.get(module, module)
    if module == "builtins" and name in _BUILTINS:
        return getattr(__import__("builtins"), name)
    if module == "collections" and name == "OrderedDict":
        return collections.OrderedDict
    if module == "_codecs" and name == "encode":
        return importlib.import_module("_codecs").encode
    if module == "numpy" and name in ("ndarray", "dtype"):
        return getattr(np, name)
    for base in ("numpy.core.", "numpy._core."):
        if module.startswith(base) and (module[len(base):], name) in _NUMPY_CORE:
            return _numpy_core_attr(module[len(base):], name)
    return None


def _check_dtype_state(dtype: np.dtype, state, path) -> None:
    """Refuse a BUILD that would give a dtype fields, a subarray or flags other than its own.

    numpy's ``dtype.__setstate__`` trusts its state: a crafted one can declare an object field with the
    list-pickle flag cleared, after which an allowed array rebuild turns raw file bytes into object pointers
    (memory corruption). Data pickles only ever restore plain dtypes with their own flags.
    """
    ok = (isinstance(state, tuple) and len(state) in (8, 9) and state[2] is None and state[3] is None
          and state[4] is None and isinstance(state[7], int) and state[7] == dtype.flags)
    if not ok:
        raise BadInput("pickle restores a numpy dtype with fields, a subarray or foreign flags; a data pickle "
                       "never needs that, refusing to load it", path)


class _AllowListUnpickler(pickle._Unpickler):
    """Pure-Python unpickler (its BUILD opcode can be checked; the C one's cannot) with an allow-list."""

    dispatch = dict(pickle._Unpickler.dispatch)

    def __init__(self, file, path):
        super().__init__(file)
        self._path = path

    def find_class(self, module, name):
        obj = _resolve(module, name)
        if obj is None:
            raise BadInput(f"pickle references {module}.{name}, which is not on the allow-list of a data pickle "
                           "(builtin containers and numpy arrays only); refusing to load it", self._path)
        return obj

    def load_build(self):
        inst, state = self.stack[-2], self.stack[-1]
        if isinstance(inst, np.dtype):
            _check_dtype_state(inst, state, self._path)
        elif not isinstance(inst, np.ndarray):
            raise BadInput(f"pickle sets the state of a {type(inst).__name__} object; a data pickle only "
                           "restores arrays and dtypes, refusing to load it", self._path)
        super().load_build()

    dispatch[pickle.BUILD[0]] = load_build


def loads(data: bytes, path="<bytes>"):
    """Unpickle ``data`` with the allow-list; ``path`` names the source in errors."""
    try:
        return _AllowListUnpickler(io.BytesIO(data), path).load()
    except BadInput:
        raise
    except EOFError:
        raise BadInput("pickle is truncated (unexpected end of data)", path) from None
    except (pickle.UnpicklingError, ValueError, TypeError, IndexError, KeyError, AttributeError,
            MemoryError, UnicodeDecodeError, OverflowError) as e:
        raise BadInput(f"pickle is corrupt or truncated ({type(e).__name__}: {e})", path) from None


def load_pickle(path):
    """Read and unpickle a file with the allow-list. Raises BadInput naming the file on any problem."""
    return loads(read_bytes(path), path)
