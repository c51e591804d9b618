"""Read and write SMPL-format body model files as :class:`BodyModelData`.

Three formats, chosen by the file suffix:

``.pkl`` / ``.pickle``
    The official SMPL release: a Python-2 pickle of a dict whose arrays are numpy arrays,
    chumpy ``Ch`` objects (``shapedirs``, sometimes ``weights``) and a scipy CSC ``J_regressor``.
    Read with a restricted unpickler that needs neither chumpy nor trust in the file: chumpy
    classes become inert stand-ins whose ``x`` is read back as an array, scipy matrices are
    rebuilt from their stored index arrays, numpy arrays are rebuilt by numpy itself, and any
    other class is refused before it can be called.
``.npz``
    The smplx layout (dense ``J_regressor`` (K, N) and ``weights`` (N, K), ``posedirs``
    (N, 3, P)), or tifusion's compact layout, which stores the two sparse matrices as
    ``<key>_csr_data/indices/indptr/shape`` and may carry ``meta_json``. Read with
    ``allow_pickle=False``; members the loader does not use are never read.
``.json``
    One object with the same key names, arrays as nested lists; a sparse matrix may be dense or
    ``{"shape": [R, C], "row": [...], "col": [...], "data": [...]}`` (COO).

Every loader ends with :meth:`BodyModelData.validate`, so a file that loads is a usable model;
every malformed file raises :class:`ModelFormatError` naming the file and the key. The writers
are atomic: they write a temporary file beside the target and ``os.replace`` it into place.
"""

from __future__ import annotations

import codecs
import copyreg
import errno
import importlib
import json
import pickle
import zipfile
import zlib
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from .data import BodyModelData, ModelFormatError

__all__ = [
    "SMPL_JOINT_NAMES",
    "BUILTIN_REBUILD_HINT",
    "load_body_data",
    "load_body",
    "load_builtin",
    "builtin_path",
    "save_npz",
    "save_json",
]

#: The 24 SMPL joints in kinematic-tree order (the official files carry no names).
SMPL_JOINT_NAMES = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar",
    "right_collar", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    "left_wrist", "right_wrist", "left_hand", "right_hand",
)

BUILTIN_REBUILD_HINT = "rebuild it with `python -m tifusion.body.build_builtin`"

_PKL_SUFFIXES = (".pkl", ".pickle")
_SPARSE_KEYS = ("J_regressor", "weights")


# ----------------------------------------------------------------------------------------------
# Public entry points


def load_body_data(path) -> BodyModelData:
    """Load an SMPL-format body model from a ``.pkl``, ``.npz`` or ``.json`` file.

    Raises FileNotFoundError when the file does not exist and ModelFormatError (naming the file
    and, where there is one, the key) for an unknown suffix or any malformed content. The
    returned data is validated and its ``source`` is the path.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(errno.ENOENT, "no such body model file", str(path))
    suffix = path.suffix.lower()
    if suffix in _PKL_SUFFIXES:
        fields = _read_pkl(path)
    elif suffix == ".npz":
        fields = _read_npz(path)
    elif suffix == ".json":
        fields = _read_json(path)
    else:
        raise ModelFormatError(
            path, f"unknown body model file type {path.suffix!r} (expected .pkl, .npz or .json)")
    return _assemble(path, fields)


def builtin_path() -> Path:
    """Where the built-in body model lives: ``tifusion/data/builtin_body.npz``."""
    package = importlib.import_module("tifusion.data")
    return Path(package.__file__).resolve().parent / "builtin_body.npz"


def load_builtin() -> BodyModelData:
    """Load the built-in SMPL-format body shipped with tifusion; ``source`` is ``"builtin"``.

    Raises FileNotFoundError, saying how to rebuild it, when the file is missing.
    """
    path = builtin_path()
    if not path.is_file():
        raise FileNotFoundError(
            errno.ENOENT, f"the built-in body model is missing; {BUILTIN_REBUILD_HINT}", str(path))
    data = load_body_data(path)
    data.source = "builtin"
    return data


def load_body(spec) -> BodyModelData:
    """Load ``"builtin"`` (the built-in body) or a model file path: the CLI's ``--model`` rule."""
    if isinstance(spec, str) and spec == "builtin":
        return load_builtin()
    return load_body_data(spec)


def save_npz(data: BodyModelData, path, *, compact: bool = False,
             float_dtype=np.float32) -> Path:
    """Write ``data`` as an ``.npz`` that smplx reads (or, with ``compact=True``, tifusion's
    compact layout); atomic, so a failed write leaves any file already at ``path`` intact.

    smplx layout: ``v_template`` (N, 3), ``shapedirs`` (N, 3, B), ``posedirs`` (N, 3, P) (zeros
    when the model has none — smplx always reads one), dense ``J_regressor`` (K, N) and
    ``weights`` (N, K), ``kintree_table`` (2, K) int64 with -1 as the root's parent (smplx
    overwrites the root's parent itself, so -1 and the official uint32 marker both work), ``f``
    (F, 3) int64, ``joint_names``, and ``meta_json`` when ``data.meta`` is not empty.
    Compact layout: the same, with the two sparse matrices as ``<key>_csr_{data,indices,indptr,
    shape}`` and no ``posedirs`` member when the model has none. Floats are written as
    ``float_dtype`` (float32 by default, what smplx computes in). Returns the path.
    """
    data.validate()
    path = Path(path)
    arrays = _npz_arrays(data, compact=compact, float_dtype=np.dtype(float_dtype))

    def write(fh):
        np.savez(fh, **arrays)

    _atomic_write(path, write, binary=True)
    return path


def save_json(data: BodyModelData, path) -> Path:
    """Write ``data`` as JSON (sparse matrices as COO), atomically; returns the path.

    Floats are written with Python's shortest round-trip repr, so a load gives back the same
    float64 values.
    """
    data.validate()
    path = Path(path)
    doc = {
        "v_template": data.v_template.tolist(),
        "shapedirs": data.shapedirs.tolist(),
        "posedirs": None if data.posedirs is None else data.posedirs.tolist(),
        "J_regressor": _coo_json(data.J_regressor),
        "weights": _coo_json(data.weights),
        "kintree_table": _kintree_table(data.parents).tolist(),
        "f": data.faces.tolist(),
        "joint_names": list(data.joint_names),
        "meta": _jsonable(data.meta),
    }

    def write(fh):
        json.dump(doc, fh, separators=(",", ":"), allow_nan=False)
        fh.write("\n")

    _atomic_write(path, write, binary=False)
    return path


# ----------------------------------------------------------------------------------------------
# Assembly shared by every format


def _assemble(path: Path, fields: dict) -> BodyModelData:
    """Build and validate BodyModelData from a format-neutral dict of keys read from a file."""
    src = str(path)

    def need(key):
        if fields.get(key) is None:
            raise ModelFormatError(src, f"key {key!r}: missing")
        return fields[key]

    v_template = _numeric(src, "v_template", need("v_template"))
    shapedirs = _numeric(src, "shapedirs", need("shapedirs"))
    posedirs = fields.get("posedirs")
    posedirs = None if posedirs is None else _numeric(src, "posedirs", posedirs)
    j_regressor = _matrix(src, "J_regressor", need("J_regressor"))
    weights = _matrix(src, "weights", need("weights"))
    if fields.get("kintree_table") is None and fields.get("parents") is not None:
        parents = _numeric(src, "parents", fields["parents"]).reshape(-1)
    else:
        parents = _parents_from_kintree(src, _numeric(src, "kintree_table", need("kintree_table")))
    faces = _numeric(src, "f", need("f"))

    names = fields.get("joint_names")
    if names is not None:
        names = _names(src, names)
    elif parents.shape[0] == len(SMPL_JOINT_NAMES):
        names = list(SMPL_JOINT_NAMES)

    meta = fields.get("meta") or {}
    if not isinstance(meta, dict):
        raise ModelFormatError(src, f"key 'meta': expected an object, got {type(meta).__name__}")

    data = BodyModelData(
        v_template=v_template, shapedirs=shapedirs, posedirs=posedirs,
        J_regressor=j_regressor, weights=weights, parents=parents, faces=faces,
        joint_names=names, source=src, meta=dict(meta))
    return data.validate()


def _numeric(src, key, value) -> np.ndarray:
    """``value`` as a numeric ndarray, or ModelFormatError naming the key."""
    if sp.issparse(value):
        value = value.toarray()
    try:
        arr = np.asarray(value)
    except (ValueError, TypeError) as exc:
        raise ModelFormatError(src, f"key {key!r}: not a numeric array ({exc})") from None
    if arr.dtype == object:
        try:
            arr = arr.astype(np.float64)
        except (ValueError, TypeError):
            raise ModelFormatError(src, f"key {key!r}: not a numeric array") from None
    if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_):
        raise ModelFormatError(src, f"key {key!r}: expected numbers, got dtype {arr.dtype}")
    return arr


def _matrix(src, key, value):
    """A sparse matrix kept sparse, anything else as a numeric ndarray."""
    if sp.issparse(value):
        return value
    return _numeric(src, key, value)


def _parents_from_kintree(src, table: np.ndarray) -> np.ndarray:
    """Parent index per joint from a (2, K) kintree table: row 0 parent ids, row 1 joint ids.

    The official files number joints 0..K-1 in row 1; when they don't, parent ids are mapped
    through row 1 to column positions, the way the SMPL reference loader does.
    """
    if table.ndim != 2 or table.shape[0] != 2 or table.shape[1] < 1:
        raise ModelFormatError(src, f"key 'kintree_table': expected (2, K), got {table.shape}")
    if not np.issubdtype(table.dtype, np.integer):
        if not np.all(np.isfinite(table)) or not np.all(np.mod(table, 1) == 0):
            raise ModelFormatError(src, "key 'kintree_table': joint ids must be integers")
    table = table.astype(np.int64)
    k = table.shape[1]
    parent_ids, joint_ids = table[0], table[1]
    if np.array_equal(joint_ids, np.arange(k)):
        return parent_ids.copy()
    if np.unique(joint_ids).size != k:
        raise ModelFormatError(src, "key 'kintree_table': joint ids in row 1 are not unique")
    order = np.argsort(joint_ids)
    pos = np.searchsorted(joint_ids[order], parent_ids)
    pos = np.clip(pos, 0, k - 1)
    found = joint_ids[order][pos] == parent_ids
    parents = np.where(found, order[pos], -1)
    return parents.astype(np.int64)


def _names(src, value) -> list:
    arr = np.asarray(value)
    if arr.ndim == 0:
        raise ModelFormatError(src, "key 'joint_names': expected a list of names")
    out = []
    for x in arr.reshape(-1).tolist():
        if isinstance(x, bytes):
            x = x.decode("utf-8", "replace")
        if not isinstance(x, str):
            raise ModelFormatError(src, f"key 'joint_names': expected strings, got {type(x).__name__}")
        out.append(x)
    return out


def _kintree_table(parents: np.ndarray) -> np.ndarray:
    """(2, K) int64: parents (root -1) over joint ids 0..K-1."""
    k = parents.shape[0]
    return np.stack([parents.astype(np.int64), np.arange(k, dtype=np.int64)])


def _jsonable(meta: dict) -> dict:
    try:
        return json.loads(json.dumps(meta, default=_json_default))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"meta is not JSON-serialisable: {exc}") from None


def _json_default(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON-serialisable")


# ----------------------------------------------------------------------------------------------
# .npz


def _read_npz(path: Path) -> dict:
    src = str(path)
    try:
        archive = np.load(path, allow_pickle=False)
    except ValueError as exc:
        if "pickle" in str(exc):
            # numpy falls back to unpickling a file that is neither a zip nor a .npy array.
            raise ModelFormatError(src, "not an npz archive (no zip or .npy header; pickled data "
                                        "is never loaded)") from None
        raise ModelFormatError(src, f"not an npz archive ({exc})") from None
    except (zipfile.BadZipFile, EOFError, OSError) as exc:
        raise ModelFormatError(src, f"not a readable npz archive ({exc})") from None
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise ModelFormatError(src, "not an npz archive (a single .npy array)")
    with archive:
        members = set(archive.files)

        def get(key):
            if key not in members:
                return None
            try:
                return archive[key]
            except ValueError as exc:
                if "allow_pickle" in str(exc) or "Object arrays" in str(exc):
                    raise ModelFormatError(
                        src, f"key {key!r}: a pickled object array; refused (object arrays are "
                        "never unpickled, they could run code)") from None
                raise ModelFormatError(src, f"key {key!r}: unreadable ({exc})") from None
            except (zipfile.BadZipFile, EOFError, OSError, zlib.error, KeyError) as exc:
                raise ModelFormatError(src, f"key {key!r}: unreadable, the archive is damaged ({exc})") from None

        fields = {}
        for key in ("v_template", "shapedirs", "posedirs", "kintree_table", "parents", "f",
                    "joint_names"):
            fields[key] = get(key)
        for key in _SPARSE_KEYS:
            dense = get(key)
            if dense is not None:
                fields[key] = dense
            elif f"{key}_csr_data" in members:
                fields[key] = _csr_from_members(src, key, get)
            else:
                fields[key] = None
        meta = get("meta_json")
        if meta is not None:
            fields["meta"] = _parse_meta_json(src, meta)
    return fields


def _csr_from_members(src, key, get) -> sp.csr_matrix:
    parts = {}
    for part in ("data", "indices", "indptr", "shape"):
        name = f"{key}_csr_{part}"
        value = get(name)
        if value is None:
            raise ModelFormatError(src, f"key {name!r}: missing (needed with {key}_csr_data)")
        parts[part] = _numeric(src, name, value)
    shape = parts["shape"].reshape(-1)
    if shape.shape != (2,) or not np.issubdtype(shape.dtype, np.integer) or shape.min() < 0:
        raise ModelFormatError(src, f"key '{key}_csr_shape': expected two non-negative integers, got {shape.tolist()}")
    for part in ("indices", "indptr"):
        if not np.issubdtype(parts[part].dtype, np.integer):
            raise ModelFormatError(src, f"key '{key}_csr_{part}': expected integers, got {parts[part].dtype}")
    try:
        m = sp.csr_matrix((parts["data"].reshape(-1), parts["indices"].reshape(-1),
                           parts["indptr"].reshape(-1)), shape=(int(shape[0]), int(shape[1])))
        m.check_format(full_check=True)
    except (ValueError, TypeError, IndexError) as exc:
        raise ModelFormatError(src, f"key '{key}_csr_*': not a valid CSR matrix ({exc})") from None
    return m


def _parse_meta_json(src, value) -> dict:
    arr = np.asarray(value)
    if arr.dtype.kind not in "US" or arr.size != 1:
        raise ModelFormatError(src, f"key 'meta_json': expected a 0-d string array, got {arr.dtype} {arr.shape}")
    text = arr.reshape(()).item()
    if isinstance(text, bytes):
        text = text.decode("utf-8", "replace")
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ModelFormatError(src, f"key 'meta_json': invalid JSON at line {exc.lineno} column {exc.colno}: {exc.msg}") from None
    if not isinstance(meta, dict):
        raise ModelFormatError(src, f"key 'meta_json': expected a JSON object, got {type(meta).__name__}")
    return meta


def _npz_arrays(data: BodyModelData, *, compact: bool, float_dtype: np.dtype) -> dict:
    n, k = data.num_vertices, data.num_joints
    out = {
        "v_template": data.v_template.astype(float_dtype),
        "shapedirs": data.shapedirs.astype(float_dtype),
        "kintree_table": _kintree_table(data.parents),
        "f": data.faces.astype(np.int64),
        "joint_names": np.array([str(x) for x in data.joint_names], dtype=np.str_),
    }
    if data.posedirs is not None:
        out["posedirs"] = data.posedirs.astype(float_dtype)
    elif not compact:
        out["posedirs"] = np.zeros((n, 3, 9 * (k - 1)), dtype=float_dtype)
    for key in _SPARSE_KEYS:
        m = sp.csr_matrix(getattr(data, key))
        if compact:
            m.sort_indices()
            out[f"{key}_csr_data"] = m.data.astype(float_dtype)
            out[f"{key}_csr_indices"] = m.indices.astype(np.int32)
            out[f"{key}_csr_indptr"] = m.indptr.astype(np.int64)
            out[f"{key}_csr_shape"] = np.array(m.shape, dtype=np.int64)
        else:
            out[key] = m.toarray().astype(float_dtype)
    if data.meta:
        out["meta_json"] = np.array(json.dumps(_jsonable(data.meta), sort_keys=True))
    return out


# ----------------------------------------------------------------------------------------------
# .json


def _read_json(path: Path) -> dict:
    src = str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ModelFormatError(src, f"not UTF-8 text ({exc})") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ModelFormatError(src, f"invalid JSON at line {exc.lineno} column {exc.colno}: {exc.msg}") from None
    if not isinstance(doc, dict):
        raise ModelFormatError(src, f"expected a JSON object at the top level, got {type(doc).__name__}")
    fields = {key: doc.get(key) for key in ("v_template", "shapedirs", "posedirs", "kintree_table",
                                            "parents", "f", "joint_names", "meta")}
    for key in _SPARSE_KEYS:
        value = doc.get(key)
        fields[key] = _coo_from_json(src, key, value) if isinstance(value, dict) else value
    if fields["joint_names"] is not None and not isinstance(fields["joint_names"], list):
        raise ModelFormatError(src, "key 'joint_names': expected a list of names")
    return fields


def _coo_from_json(src, key, obj: dict) -> sp.coo_matrix:
    missing = [p for p in ("shape", "row", "col", "data") if p not in obj]
    if missing:
        raise ModelFormatError(src, f"key {key!r}: a sparse matrix needs shape, row, col and data; "
                                    f"missing {', '.join(missing)}")
    shape = _numeric(src, f"{key}.shape", obj["shape"]).reshape(-1)
    row = _numeric(src, f"{key}.row", obj["row"]).reshape(-1)
    col = _numeric(src, f"{key}.col", obj["col"]).reshape(-1)
    val = _numeric(src, f"{key}.data", obj["data"]).reshape(-1).astype(np.float64)
    if shape.shape != (2,) or not np.issubdtype(shape.dtype, np.integer) or shape.min() < 0:
        raise ModelFormatError(src, f"key '{key}.shape': expected [rows, cols], got {obj['shape']!r}")
    if not (row.shape == col.shape == val.shape):
        raise ModelFormatError(src, f"key {key!r}: row, col and data lengths differ "
                                    f"({row.size}, {col.size}, {val.size})")
    for name, idx, bound in (("row", row, shape[0]), ("col", col, shape[1])):
        if idx.size and not np.issubdtype(idx.dtype, np.integer):
            raise ModelFormatError(src, f"key '{key}.{name}': indices must be integers")
        if idx.size and (idx.min() < 0 or idx.max() >= bound):
            raise ModelFormatError(src, f"key '{key}.{name}': index out of range [0, {bound})")
    return sp.coo_matrix((val, (row.astype(np.int64), col.astype(np.int64))),
                         shape=(int(shape[0]), int(shape[1])))


def _coo_json(m) -> dict:
    coo = sp.coo_matrix(m)
    return {"shape": [int(coo.shape[0]), int(coo.shape[1])], "row": coo.row.tolist(),
            "col": coo.col.tolist(), "data": coo.data.tolist()}


# ----------------------------------------------------------------------------------------------
# .pkl: the restricted unpickler


class _InertNode:
    """Base of the unpickler's stand-ins: constructing one runs nothing and keeps only its state."""

    def __new__(cls, *args, **kwargs):
        obj = object.__new__(cls)
        obj.state = {}
        return obj

    def __init__(self, *args, **kwargs):
        pass


class _ChumpyNode(_InertNode):
    """Inert stand-in for a pickled chumpy object: it keeps the pickled state and nothing else.

    chumpy's ``Ch.__getstate__`` pickles the instance ``__dict__``; a plain ``Ch`` holds its value
    under ``x``, a derived node its operands (``a``, ``b``) and parameters. :func:`_chumpy_value`
    evaluates the few node types a model file plausibly holds.
    """

    chumpy_class = "chumpy.ch.Ch"

    def __setstate__(self, state):
        if isinstance(state, tuple) and len(state) == 2:  # (dict state, slot state)
            merged = {}
            for part in state:
                if isinstance(part, dict):
                    merged.update(part)
            state = merged
        self.state = state if isinstance(state, dict) else {"x": state}


class _SparseNode(_InertNode):
    """Inert stand-in for a pickled scipy sparse matrix; rebuilt from its stored index arrays.

    Rebuilding from ``data``/``indices``/``indptr``/``shape`` rather than restoring the scipy
    object's ``__dict__`` works across scipy versions (the attribute set has changed over time).
    """

    fmt = "csc"

    def __setstate__(self, state):
        self.state = state if isinstance(state, dict) else {}


_CHUMPY_CLASSES: dict = {}
_SPARSE_CLASSES = {
    fmt: type(f"_Sparse_{fmt}", (_SparseNode,), {"fmt": fmt}) for fmt in ("csc", "csr", "coo")
}


def _chumpy_class(module: str, name: str) -> type:
    qual = f"{module}.{name}"
    if qual not in _CHUMPY_CLASSES:
        _CHUMPY_CLASSES[qual] = type(f"_Chumpy_{name}", (_ChumpyNode,), {"chumpy_class": qual})
    return _CHUMPY_CLASSES[qual]


def _latin1_encode(obj, encoding="latin1", errors="strict"):
    """``_codecs.encode`` as Python-3 protocol-2 pickles use it for bytes, text codecs only."""
    if codecs.lookup(encoding).name not in ("iso8859-1", "latin-1", "utf-8", "ascii"):
        raise pickle.UnpicklingError(f"_codecs.encode with codec {encoding!r} is not allowed")
    return codecs.encode(obj, encoding, errors)


def _numpy_globals() -> dict:
    """numpy callables that rebuild arrays, dtypes and scalars, under every module path numpy
    has pickled them from (numpy 1 wrote ``numpy.core``, numpy 2 writes ``numpy._core``)."""
    reconstruct = np.zeros(1).__reduce__()[0]
    scalar = np.float64(0).__reduce__()[0]
    allowed = {}
    for mod in ("numpy.core.multiarray", "numpy._core.multiarray"):
        allowed[(mod, "_reconstruct")] = reconstruct
        allowed[(mod, "scalar")] = scalar
    numeric = None
    for modname in ("numpy._core.numeric", "numpy.core.numeric"):
        try:
            numeric = importlib.import_module(modname)
            break
        except ImportError:
            continue
    if numeric is not None and hasattr(numeric, "_frombuffer"):
        for mod in ("numpy.core.numeric", "numpy._core.numeric"):
            allowed[(mod, "_frombuffer")] = numeric._frombuffer
    allowed[("numpy", "ndarray")] = np.ndarray
    allowed[("numpy", "dtype")] = np.dtype
    return allowed


_BUILTINS_ALLOWED = {"set": set, "frozenset": frozenset, "object": object,
                     "bytearray": bytearray, "complex": complex}


class _RestrictedUnpickler(pickle.Unpickler):
    """Unpickle SMPL model files without chumpy: numpy, scipy.sparse and chumpy data only.

    ``find_class`` is the only way a pickle can reach a Python callable, so refusing every class
    outside the allow-list there means nothing else in the file can run.
    """

    def __init__(self, file, source: str):
        super().__init__(file, encoding="latin1")
        self.source = source
        self._numpy = _numpy_globals()

    def find_class(self, module, name):
        if (module, name) in self._numpy:
            return self._numpy[(module, name)]
        if module in ("__builtin__", "builtins") and name in _BUILTINS_ALLOWED:
            return _BUILTINS_ALLOWED[name]
        if module in ("copy_reg", "copyreg") and name == "_reconstructor":
            # Protocol 0/1 pickles build objects with copy_reg._reconstructor(cls, base, state);
            # cls and base come through find_class too, so only allowed classes get built.
            return copyreg._reconstructor
        if module == "_codecs" and name == "encode":
            return _latin1_encode
        if module == "chumpy" or module.startswith("chumpy."):
            return _chumpy_class(module, name)
        if module == "scipy.sparse" or module.startswith("scipy.sparse."):
            for fmt, cls in _SPARSE_CLASSES.items():
                if name in (f"{fmt}_matrix", f"{fmt}_array"):
                    return cls
        raise ModelFormatError(
            self.source, f"refused to unpickle class {module}.{name}: a body model pickle may hold "
                         "only numpy arrays, scipy sparse matrices and chumpy arrays")


def _read_pkl(path: Path) -> dict:
    src = str(path)
    with open(path, "rb") as fh:
        try:
            obj = _RestrictedUnpickler(fh, src).load()
        except ModelFormatError:
            raise
        except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError,
                IndexError, KeyError, UnicodeDecodeError, OverflowError, MemoryError,
                RecursionError) as exc:
            raise ModelFormatError(src, f"not a readable body model pickle ({type(exc).__name__}: {exc})") from None
    if not isinstance(obj, dict):
        raise ModelFormatError(src, f"expected a pickled dict of arrays, got {type(obj).__name__}")
    model = {(k.decode("latin1") if isinstance(k, bytes) else k): v for k, v in obj.items()}

    fields = {}
    for key in ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "kintree_table",
                "f", "joint_names"):
        if key in model:
            fields[key] = _pkl_value(src, key, model[key])
    meta = {"format": "smpl-pkl"}
    for key in ("bs_style", "bs_type"):
        value = model.get(key)
        if isinstance(value, bytes):
            value = value.decode("latin1")
        if isinstance(value, str):
            meta[key] = value
    fields["meta"] = meta
    return fields


def _pkl_value(src, key, value):
    """A top-level pickled value as an ndarray or scipy sparse matrix."""
    if isinstance(value, _SparseNode):
        return _sparse_value(src, key, value)
    if isinstance(value, _ChumpyNode):
        return _chumpy_value(src, key, value, depth=0)
    return value


def _sparse_value(src, key, node: _SparseNode):
    st = node.state
    shape = st.get("_shape", st.get("shape"))
    try:
        shape = (int(shape[0]), int(shape[1]))
        if node.fmt == "coo":
            m = sp.coo_matrix((np.asarray(st["data"]), (np.asarray(st["row"]), np.asarray(st["col"]))),
                              shape=shape)
        else:
            cls = sp.csc_matrix if node.fmt == "csc" else sp.csr_matrix
            m = cls((np.asarray(st["data"]), np.asarray(st["indices"]), np.asarray(st["indptr"])),
                    shape=shape)
            m.check_format(full_check=True)
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise ModelFormatError(src, f"key {key!r}: a pickled scipy {node.fmt} matrix that cannot be "
                                    f"rebuilt ({type(exc).__name__}: {exc})") from None
    return m


def _chumpy_value(src, key, node, depth: int) -> np.ndarray:
    """Evaluate a pickled chumpy node to an ndarray: ``Ch`` (its ``x``) and a few reorderings."""
    if depth > 64:
        raise ModelFormatError(src, f"key {key!r}: chumpy expression nested too deeply")
    if not isinstance(node, _ChumpyNode):
        if isinstance(node, _SparseNode):
            return _sparse_value(src, key, node).toarray()
        return np.asarray(node)
    st = node.state
    kind = node.chumpy_class.rsplit(".", 1)[-1]

    def ev(name):
        if name not in st:
            raise ModelFormatError(src, f"key {key!r}: chumpy {node.chumpy_class} without {name!r}")
        return _chumpy_value(src, key, st[name], depth + 1)

    try:
        if "x" in st and kind in ("Ch", "array"):
            return np.asarray(ev("x"))
        if kind == "Select":
            idxs = np.asarray(st["idxs"]).astype(np.int64).reshape(-1)
            out = np.asarray(ev("a")).reshape(-1)[idxs]
            shape = st.get("preferred_shape")
            return out.reshape(shape) if shape is not None else out
        if kind == "reshape":
            return np.asarray(ev("a")).reshape(st["newshape"])
        if kind == "transpose":
            return np.transpose(ev("a"), st.get("axes"))
        if kind == "ravel":
            return np.asarray(ev("a")).ravel()
        binary = {"add": np.add, "subtract": np.subtract, "multiply": np.multiply,
                  "divide": np.divide}
        if kind in binary:
            return binary[kind](ev("a"), ev("b"))
        if kind == "negative":
            return -np.asarray(ev("x") if "x" in st else ev("a"))
        if "x" in st:
            return np.asarray(ev("x"))
    except ModelFormatError:
        raise
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise ModelFormatError(src, f"key {key!r}: chumpy {node.chumpy_class} cannot be evaluated "
                                    f"({type(exc).__name__}: {exc})") from None
    raise ModelFormatError(src, f"key {key!r}: chumpy expression {node.chumpy_class} cannot be "
                                "evaluated without chumpy; convert the file with chumpy installed")


# ----------------------------------------------------------------------------------------------
# Atomic writes


def _atomic_write(path: Path, write, *, binary: bool) -> None:
    """Write through ``write(fh)`` atomically (``tifusion.io.atomic``): the old file stays on failure."""
    from tifusion.io.atomic import atomic_write

    atomic_write(path, write, binary=binary, fsync=True)
