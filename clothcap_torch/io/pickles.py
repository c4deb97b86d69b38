"""Pickled data from untrusted files, without running code.

SMPL-family ``.pkl`` body models, their ``.npz`` files with object arrays, and the 4D-DRESS /
X-Humans ``mesh-f*.pkl``, ``atlas-f*.pkl``, ``label-f*.pkl`` and ``basic_info.pkl`` files are
pickles. They are downloaded from the internet and shared between labs, and ``pickle.load``
runs whatever callable a file names. Here a pickle may only build plain data: builtins
containers and scalars, numpy arrays, dtypes and scalars, scipy sparse matrices and (for SMPL
files only) chumpy objects, read as stubs. Any other class or function is refused with an
:class:`UntrustedPickleError` naming it, before it is called.
"""

from __future__ import annotations

import _compat_pickle
import io
import os
import pickle
import struct
import zipfile
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import scipy.sparse

from ..errors import ClothCapError


class UntrustedPickleError(ClothCapError):
    """A pickle names a class or function outside the plain data a scan or body model needs."""


#: (module, name) pairs a pickle may name; numpy.core.* is also accepted as numpy._core.*
_ALLOWED = {
    ("builtins", name) for name in (
        "dict", "list", "tuple", "set", "frozenset", "bytearray", "bytes", "str", "int",
        "float", "complex", "bool", "object", "slice", "range")
} | {
    ("collections", "OrderedDict"), ("collections", "defaultdict"),
    ("copyreg", "_reconstructor"),        # protocol 0/1 objects; the class is checked too
    ("_codecs", "encode"),                # Python 2 byte strings read under Python 3
    ("numpy", "ndarray"), ("numpy", "dtype"),
    ("numpy.core.multiarray", "_reconstruct"), ("numpy.core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"),
}
#: scipy sparse classes (their module moved between scipy versions: scipy.sparse.csc,
#: scipy.sparse._csc, scipy.sparse.compressed, ...)
_SPARSE = {f"{kind}_{form}" for kind in ("csc", "csr", "coo", "lil", "dok", "bsr", "dia")
           for form in ("matrix", "array")}


class ChumpyStub:
    """Stands in for every chumpy class; a ``Ch`` keeps its value in ``x``."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        pass

    def __setstate__(self, state: Any) -> None:
        if isinstance(state, dict):
            self.__dict__.update(state)
        else:
            self.__dict__["x"] = state


def _numpy_dtype_class(name: str) -> Any:
    """numpy >= 1.25 pickles a dtype's class as ``numpy.dtypes.Float64DType`` and the like."""
    import numpy.dtypes

    cls = getattr(numpy.dtypes, name, None)
    if isinstance(cls, type) and issubclass(cls, np.dtype):
        return cls
    return None


class RestrictedUnpickler(pickle.Unpickler):
    """A :class:`pickle.Unpickler` that builds plain data only (see the module docstring)."""

    def __init__(self, handle: BinaryIO, source: str, allow_chumpy: bool = False,
                 encoding: str = "latin1"):
        super().__init__(handle, encoding=encoding)
        self.source = source
        self.allow_chumpy = allow_chumpy

    def find_class(self, module: str, name: str) -> Any:
        # Python 2 names (copy_reg, __builtin__), as pickle itself maps them for protocol < 3
        if (module, name) in _compat_pickle.NAME_MAPPING:
            module, name = _compat_pickle.NAME_MAPPING[(module, name)]
        elif module in _compat_pickle.IMPORT_MAPPING:
            module = _compat_pickle.IMPORT_MAPPING[module]
        if self.allow_chumpy and (module == "chumpy" or module.startswith("chumpy.")):
            return ChumpyStub
        if module.startswith("scipy.sparse") and name in _SPARSE:
            return getattr(scipy.sparse, name)
        if module == "numpy.dtypes":
            cls = _numpy_dtype_class(name)
            if cls is not None:
                return cls
        plain = "numpy.core" + module[len("numpy._core"):] if module.startswith(
            "numpy._core") else module
        if (plain, name) in _ALLOWED:
            if plain.startswith("numpy.core") and int(np.__version__.split(".")[0]) >= 2:
                module = "numpy._core" + plain[len("numpy.core"):]
            return super().find_class(module, name)
        raise UntrustedPickleError(
            f"{self.source} asks to build {module}.{name}, which is not plain data; it was "
            "not loaded",
            expected="numpy arrays, scipy sparse matrices and builtin containers"
                     + (" (and chumpy objects)" if self.allow_chumpy else ""),
            got=f"{module}.{name}",
            fix="a body model or scan pickle never needs this: the file may be malicious. "
                "Get it again from its source, or convert it to npz with plain arrays on a "
                "machine where running it is safe")


#: what a corrupt pickle can raise inside the restricted unpickler (beyond our typed error)
PICKLE_ERRORS = (pickle.UnpicklingError, EOFError, AttributeError, ImportError, ValueError,
                 TypeError, IndexError, KeyError, OverflowError, MemoryError, UnicodeError,
                 struct.error, zipfile.BadZipFile)


def load_pickle(path: str | os.PathLike, what: str, error: type[ClothCapError],
                allow_chumpy: bool = False) -> Any:
    """The object in the pickle file at ``path``, built by :class:`RestrictedUnpickler`.

    A class outside plain data raises :class:`UntrustedPickleError`; a missing, truncated or
    corrupt file raises ``error`` (the caller's typed error) saying that the ``what`` at
    ``path`` is not a readable pickle."""
    try:
        with open(path, "rb") as handle:
            return RestrictedUnpickler(handle, str(path), allow_chumpy=allow_chumpy).load()
    except (OSError, *PICKLE_ERRORS) as exc:
        raise error(f"{what} {path} is not a readable pickle",
                    got=f"{type(exc).__name__}: {exc}",
                    fix="check that the file is complete (download it again)") from exc


def load_npz(path: str | os.PathLike, what: str, error: type[ClothCapError]) -> dict[str, Any]:
    """Every array of an ``.npz``; object arrays (pickled inside the npz, as in some SMPL-X
    files) are built by :class:`RestrictedUnpickler`, never by ``np.load(allow_pickle=True)``.
    Errors as :func:`load_pickle`."""
    try:
        return _npz_arrays(Path(path))
    except (OSError, *PICKLE_ERRORS) as exc:
        raise error(f"{what} {path} is not a readable npz", got=f"{type(exc).__name__}: {exc}",
                    fix="check that the file is complete (download it again)") from exc


def _npz_arrays(path: Path) -> dict[str, Any]:
    arrays: dict[str, Any] = {}
    with zipfile.ZipFile(path) as archive:
        for member in archive.namelist():
            if not member.endswith(".npy"):
                continue
            key = member[:-4]
            with archive.open(member) as raw:
                handle = io.BytesIO(raw.read())
            version = np.lib.format.read_magic(handle)
            if version == (1, 0):
                _, _, dtype = np.lib.format.read_array_header_1_0(handle)
            elif version == (2, 0):
                _, _, dtype = np.lib.format.read_array_header_2_0(handle)
            else:
                raise ValueError(f"{key}: npy format version {version}, expected 1.0 or 2.0")
            if dtype.hasobject:
                value = RestrictedUnpickler(handle, f"{path}:{key}").load()
                arrays[key] = value if isinstance(value, np.ndarray) else np.asarray(value)
            else:
                handle.seek(0)
                arrays[key] = np.lib.format.read_array(handle, allow_pickle=False)
    return arrays
