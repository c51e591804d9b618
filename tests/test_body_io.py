"""Body model files: the chumpy-free SMPL .pkl reader, smplx/compact .npz, JSON, the CLI.

Every model here is a small random SMPL-format body built in a fixture; files in the official
layouts are written by hand in the tests, independently of the writers under test.
"""

from __future__ import annotations

import json
import os
import pickle
import re
import subprocess
import sys
import types

import numpy as np
import pytest
import scipy.sparse as sp

from conftest import TOL_F64
from tifusion.body.data import BodyModelData, ModelFormatError
from tifusion.body import io as body_io
from tifusion.body.io import (SMPL_JOINT_NAMES, builtin_path, load_body_data, load_builtin,
                              save_json, save_npz)
from tifusion.cli import main

# float32 storage (the smplx .npz layout) of values with |x| <= 2: half an ulp is 1.2e-7.
TOL_IO = 1e-6

N, K, B = 60, 5, 4
PARENTS = np.array([-1, 0, 1, 1, 0])  # a chain 0-1-2 with a branch 1-3 and a second limb 0-4


# ----------------------------------------------------------------------------------------------
# The random model


@pytest.fixture
def model() -> BodyModelData:
    rng = np.random.default_rng(7)
    v = rng.uniform(-1.0, 1.0, (N, 3))
    shapedirs = rng.normal(0.0, 0.01, (N, 3, B))
    posedirs = rng.normal(0.0, 0.005, (N, 3, 9 * (K - 1)))
    jr = np.zeros((K, N))
    for j in range(K):
        cols = rng.choice(N, 4, replace=False)
        w = rng.uniform(0.1, 1.0, 4)
        jr[j, cols] = w / w.sum()
    weights = np.zeros((N, K))
    for i in range(N):
        js = rng.choice(K, 2, replace=False)
        w = rng.uniform(0.1, 1.0, 2)
        weights[i, js] = w / w.sum()
    faces = np.array([rng.choice(N, 3, replace=False) for _ in range(40)])
    data = BodyModelData(v_template=v, shapedirs=shapedirs, posedirs=posedirs,
                         J_regressor=sp.csr_matrix(jr), weights=sp.csr_matrix(weights),
                         parents=PARENTS.copy(), faces=faces,
                         joint_names=["root", "spine", "head", "arm", "leg"])
    return data.validate()


def assert_same_model(a: BodyModelData, b: BodyModelData, tol: float) -> None:
    np.testing.assert_allclose(a.v_template, b.v_template, rtol=0, atol=tol)
    np.testing.assert_allclose(a.shapedirs, b.shapedirs, rtol=0, atol=tol)
    assert (a.posedirs is None) == (b.posedirs is None)
    if a.posedirs is not None:
        np.testing.assert_allclose(a.posedirs, b.posedirs, rtol=0, atol=tol)
    np.testing.assert_allclose(a.J_regressor.toarray(), b.J_regressor.toarray(), rtol=0, atol=tol)
    np.testing.assert_allclose(a.weights.toarray(), b.weights.toarray(), rtol=0, atol=tol)
    np.testing.assert_array_equal(a.parents, b.parents)
    np.testing.assert_array_equal(a.faces, b.faces)
    assert list(a.joint_names) == list(b.joint_names)


def smplx_arrays(m: BodyModelData) -> dict:
    """The smplx .npz layout, written out by hand."""
    kt = np.stack([m.parents, np.arange(K)]).astype(np.int64)
    return dict(v_template=m.v_template, shapedirs=m.shapedirs, posedirs=m.posedirs,
                J_regressor=m.J_regressor.toarray(), weights=m.weights.toarray(),
                kintree_table=kt, f=m.faces, joint_names=np.array(m.joint_names))


def json_doc(m: BodyModelData) -> dict:
    """A JSON model written out by hand: J_regressor as COO, weights dense."""
    coo = m.J_regressor.tocoo()
    return {"v_template": m.v_template.tolist(), "shapedirs": m.shapedirs.tolist(),
            "posedirs": m.posedirs.tolist(),
            "J_regressor": {"shape": list(coo.shape), "row": coo.row.tolist(),
                            "col": coo.col.tolist(), "data": coo.data.tolist()},
            "weights": m.weights.toarray().tolist(),
            "kintree_table": [m.parents.tolist(), list(range(K))], "f": m.faces.tolist(),
            "joint_names": list(m.joint_names), "meta": {"licence": "CC0-1.0"}}


# ----------------------------------------------------------------------------------------------
# The official SMPL .pkl, written as Python 2 wrote it


class Py2Pickler(pickle._Pickler):
    """Writes pickles the way Python 2 did: str and bytes as 8-bit strings (BINSTRING, which a
    latin1 load turns back into str), globals under their Python-2-era module names."""

    RENAMES = {"numpy._core.multiarray": "numpy.core.multiarray",
               "scipy.sparse._csc": "scipy.sparse.csc", "builtins": "__builtin__",
               "copyreg": "copy_reg"}

    def save_py2_string(self, obj):
        raw = obj.encode("latin1") if isinstance(obj, str) else bytes(obj)
        if len(raw) < 256:
            self.write(pickle.SHORT_BINSTRING + bytes([len(raw)]) + raw)
        else:
            self.write(pickle.BINSTRING + len(raw).to_bytes(4, "little") + raw)
        self.memoize(obj)

    # Built from the pure-Python pickler's own savers: importing Taichi imports dill, which
    # rewrites entries of pickle._Pickler.dispatch in place.
    _P = pickle._Pickler
    dispatch = {type(None): _P.save_none, bool: _P.save_bool, int: _P.save_long,
                float: _P.save_float, str: save_py2_string, bytes: save_py2_string,
                tuple: _P.save_tuple, list: _P.save_list, dict: _P.save_dict, set: _P.save_set,
                frozenset: _P.save_frozenset, type: _P.save_type,
                types.FunctionType: lambda self, obj: self.save_global(obj)}

    def save_global(self, obj, name=None):
        module = self.RENAMES.get(obj.__module__, obj.__module__)
        self.write(pickle.GLOBAL + f"{module}\n{name or obj.__qualname__}\n".encode("ascii"))
        self.memoize(obj)


def fake_chumpy():
    """Stand-ins for chumpy's classes, pickled under chumpy's names; chumpy's Ch.__getstate__
    pickles its __dict__ (value under 'x') plus bookkeeping."""

    def getstate(self):
        state = dict(self.__dict__)
        state.update(_dirty_vars={"x"}, _itr=None, _depends_on_deps={})
        return state

    def init(self, **terms):
        self.__dict__.update(terms)

    classes = {}
    for module, name in (("chumpy.ch", "Ch"), ("chumpy.reordering", "Select"),
                         ("chumpy.reordering", "transpose")):
        cls = type(name, (), {"__init__": init, "__getstate__": getstate})
        cls.__module__, cls.__qualname__ = module, name
        classes[name] = cls
    return classes


def official_pkl_dict(m: BodyModelData, ch) -> dict:
    kt = np.stack([m.parents, np.arange(K)]).astype(np.int64)
    kt[0, 0] = 4294967295
    return {
        "v_template": m.v_template,
        "shapedirs": ch["Ch"](x=m.shapedirs),
        "posedirs": m.posedirs,
        "J_regressor": sp.csc_matrix(m.J_regressor),
        "J_regressor_prior": sp.csc_matrix(m.J_regressor),
        "weights": ch["Ch"](x=m.weights.toarray()),
        "weights_prior": m.weights.toarray(),
        "kintree_table": kt.astype(np.uint32),
        "f": m.faces.astype(np.uint32),
        "J": m.J_regressor @ m.v_template,
        "vert_sym_idxs": np.arange(N),
        "bs_style": "lbs",
        "bs_type": "lrotmin",
    }


def write_py2_pickle(path, obj, protocol=2):
    with open(path, "wb") as fh:
        Py2Pickler(fh, protocol=protocol).dump(obj)


@pytest.mark.parametrize("protocol", [1, 2])
def test_official_pkl_loads_without_chumpy(model, tmp_path, monkeypatch, protocol):
    path = tmp_path / "basicModel_f_lbs_10_207_0_v1.0.0.pkl"
    write_py2_pickle(path, official_pkl_dict(model, fake_chumpy()), protocol=protocol)
    raw = path.read_bytes()
    assert b"chumpy.ch\nCh\n" in raw and b"scipy.sparse.csc\ncsc_matrix\n" in raw
    assert b"numpy.core.multiarray\n_reconstruct\n" in raw

    monkeypatch.setitem(sys.modules, "chumpy", None)  # any `import chumpy` now fails
    with pytest.raises(ImportError):
        import chumpy  # noqa: F401
    loaded = load_body_data(path)

    assert loaded.source == str(path)
    model.joint_names = [f"joint{j}" for j in range(K)]  # K != 24: generic names
    assert_same_model(loaded, model, TOL_F64)
    assert loaded.parents[0] == -1
    assert loaded.meta["bs_type"] == "lrotmin"


def test_pkl_chumpy_reordering_nodes_are_evaluated(model, tmp_path):
    ch = fake_chumpy()
    d = official_pkl_dict(model, ch)
    flat = model.posedirs.reshape(-1)
    d["posedirs"] = ch["Select"](a=ch["Ch"](x=flat), idxs=np.arange(flat.size),
                                 preferred_shape=model.posedirs.shape)
    d["v_template"] = ch["transpose"](a=ch["Ch"](x=model.v_template.T.copy()), axes=None)
    path = tmp_path / "model.pkl"
    write_py2_pickle(path, d)
    loaded = load_body_data(path)
    np.testing.assert_allclose(loaded.posedirs, model.posedirs, rtol=0, atol=TOL_F64)
    np.testing.assert_allclose(loaded.v_template, model.v_template, rtol=0, atol=TOL_F64)


def test_pkl_with_24_joints_gets_smpl_names(tmp_path):
    rng = np.random.default_rng(3)
    k, n = 24, 30
    parents = np.array([-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18,
                        19, 20, 21])
    weights = np.zeros((n, k))
    weights[np.arange(n), rng.integers(0, k, n)] = 1.0
    jr = np.zeros((k, n))
    jr[np.arange(k), rng.integers(0, n, k)] = 1.0
    kt = np.stack([parents, np.arange(k)]).astype(np.int64)
    kt[0, 0] = 4294967295
    d = {"v_template": rng.normal(size=(n, 3)), "shapedirs": rng.normal(size=(n, 3, 2)),
         "posedirs": rng.normal(size=(n, 3, 9 * (k - 1))), "J_regressor": sp.csc_matrix(jr),
         "weights": weights, "kintree_table": kt.astype(np.uint32),
         "f": np.array([[0, 1, 2], [2, 3, 4]], dtype=np.uint32)}
    path = tmp_path / "smpl24.pkl"
    write_py2_pickle(path, d)
    loaded = load_body_data(path)
    assert loaded.joint_names == list(SMPL_JOINT_NAMES)
    np.testing.assert_array_equal(loaded.parents, parents)


class _CustomPayload:
    pass


class _RunsCommand:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


class _EvalsCode:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (eval, (f"open({str(self.marker)!r}, 'w').close()",))


@pytest.mark.parametrize("payload, class_name", [
    (lambda marker: _RunsCommand(marker), "system"),
    (lambda marker: _EvalsCode(marker), "eval"),
    (lambda marker: __import__("collections").OrderedDict(a=1), "collections.OrderedDict"),
    (lambda marker: _CustomPayload(), "_CustomPayload"),
])
def test_pkl_refuses_other_classes_without_running_them(model, tmp_path, payload, class_name):
    marker = tmp_path / "marker"
    d = smplx_arrays(model)
    d["v_template"] = payload(marker)
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps(d, protocol=2))
    with pytest.raises(ModelFormatError) as err:
        load_body_data(path)
    assert str(path) in str(err.value)
    assert class_name in str(err.value)
    assert "refused" in str(err.value)
    assert not marker.exists()


def test_pkl_that_is_not_a_dict_or_not_a_pickle(tmp_path):
    path = tmp_path / "list.pkl"
    path.write_bytes(pickle.dumps([1, 2, 3], protocol=2))
    with pytest.raises(ModelFormatError, match=re.escape(str(path))):
        load_body_data(path)
    path = tmp_path / "garbage.pkl"
    path.write_bytes(b"\x80\x02not really a pickle")
    with pytest.raises(ModelFormatError, match=re.escape(str(path))):
        load_body_data(path)


# ----------------------------------------------------------------------------------------------
# .npz and .json: loading hand-written files, round trips


def test_smplx_npz_loads(model, tmp_path):
    path = tmp_path / "SMPL_TEST.npz"
    np.savez(path, **smplx_arrays(model))
    assert_same_model(load_body_data(path), model, TOL_F64)


def test_smplx_npz_posedirs_in_smplx_internal_layout(model, tmp_path):
    arrays = smplx_arrays(model)
    arrays["posedirs"] = model.posedirs.reshape(N * 3, -1).T  # (P, 3N), as smplx holds it
    path = tmp_path / "m.npz"
    np.savez(path, **arrays)
    np.testing.assert_allclose(load_body_data(path).posedirs, model.posedirs, rtol=0, atol=TOL_F64)


def test_npz_ignores_members_it_does_not_use(model, tmp_path):
    arrays = smplx_arrays(model)
    arrays["joint2num"] = np.array([{"pelvis": 0}], dtype=object)  # as in SMPL-X files
    path = tmp_path / "m.npz"
    np.savez(path, **arrays)
    assert_same_model(load_body_data(path), model, TOL_F64)


def test_json_loads_with_coo_and_dense_matrices(model, tmp_path):
    path = tmp_path / "model.json"
    path.write_text(json.dumps(json_doc(model)))
    loaded = load_body_data(path)
    assert_same_model(loaded, model, TOL_F64)
    assert loaded.meta == {"licence": "CC0-1.0"}


def test_kintree_table_with_non_sequential_joint_ids(model, tmp_path):
    doc = json_doc(model)
    ids = [10, 11, 12, 13, 14]
    doc["kintree_table"] = [[-1] + [ids[p] for p in model.parents[1:]], ids]
    path = tmp_path / "model.json"
    path.write_text(json.dumps(doc))
    np.testing.assert_array_equal(load_body_data(path).parents, model.parents)


def test_save_npz_round_trip_smplx_layout(model, tmp_path):
    model.meta = {"licence": "CC0-1.0", "units": "metres"}
    path = save_npz(model, tmp_path / "out.npz")
    with np.load(path, allow_pickle=False) as z:
        assert z["J_regressor"].shape == (K, N) and z["weights"].shape == (N, K)
        assert z["posedirs"].shape == (N, 3, 9 * (K - 1))
        assert z["kintree_table"].dtype == np.int64 and z["kintree_table"][0, 0] == -1
        assert z["v_template"].dtype == np.float32
    loaded = load_body_data(path)
    assert_same_model(loaded, model, TOL_IO)
    assert loaded.meta == model.meta


def test_save_npz_without_posedirs_writes_zeros_and_loads_as_none(model, tmp_path):
    model.posedirs = None
    path = save_npz(model, tmp_path / "out.npz")
    with np.load(path) as z:
        assert z["posedirs"].shape == (N, 3, 9 * (K - 1)) and not np.any(z["posedirs"])
    assert load_body_data(path).posedirs is None


def test_save_npz_compact_round_trip(model, tmp_path):
    model.meta = {"licence": "CC0-1.0"}
    path = save_npz(model, tmp_path / "compact.npz", compact=True)
    with np.load(path, allow_pickle=False) as z:
        assert "J_regressor" not in z.files and "weights" not in z.files
        assert z["weights_csr_data"].size == model.weights.nnz
        assert z["meta_json"].shape == ()
    loaded = load_body_data(path)
    assert_same_model(loaded, model, TOL_IO)
    assert loaded.meta == model.meta


def test_save_json_round_trip(model, tmp_path):
    model.meta = {"licence": "CC0-1.0"}
    path = save_json(model, tmp_path / "out.json")
    doc = json.loads(path.read_text())
    assert set(doc["J_regressor"]) == {"shape", "row", "col", "data"}
    loaded = load_body_data(path)
    assert_same_model(loaded, model, TOL_F64)
    assert loaded.meta == model.meta


# ----------------------------------------------------------------------------------------------
# Malformed files: each error names the file and the key


def _write(fmt, tmp_path, model, edit):
    """Write the model in ``fmt`` (npz or json) after ``edit(fields)`` changes its fields."""
    if fmt == "npz":
        fields = smplx_arrays(model)
        edit(fields)
        path = tmp_path / "bad.npz"
        np.savez(path, **fields)
    else:
        fields = json_doc(model)
        edit(fields)
        fields = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in fields.items()}
        path = tmp_path / "bad.json"
        path.write_text(json.dumps(fields))
    return path


def _drop_v_template(d):
    del d["v_template"]


def _wrong_weights_shape(d):
    d["weights"] = np.full((N, K + 1), 1.0 / (K + 1))


def _rows_not_one(d):
    w = np.asarray(d["weights"], dtype=float)
    w[7] *= 0.5
    d["weights"] = w


def _parents_out_of_order(d):
    kt = np.asarray(d["kintree_table"]).copy()
    kt[0, 2] = 3  # joint 2's parent comes after it
    d["kintree_table"] = kt


def _nan_shapedirs(d):
    s = np.array(d["shapedirs"], dtype=float)
    s[3, 1, 2] = np.nan
    d["shapedirs"] = s


def _ragged_faces(d):
    d["f"] = [[0, 1, 2], [3, 4]]


@pytest.mark.parametrize("fmt", ["npz", "json"])
@pytest.mark.parametrize("edit, key, words", [
    (_drop_v_template, "v_template", "missing"),
    (_wrong_weights_shape, "weights", f"expected ({N}, {K})"),
    (_rows_not_one, "weights", "sum to 1"),
    (_parents_out_of_order, "kintree_table", "parents must precede children"),
    (_nan_shapedirs, "shapedirs", "NaN"),
])
def test_malformed_model_names_file_and_key(model, tmp_path, fmt, edit, key, words):
    path = _write(fmt, tmp_path, model, edit)
    with pytest.raises(ModelFormatError) as err:
        load_body_data(path)
    msg = str(err.value)
    assert msg.startswith(f"{path}: key {key!r}")
    assert words in msg
    assert err.value.source == str(path)


def test_ragged_json_array_names_the_key(model, tmp_path):
    path = _write("json", tmp_path, model, _ragged_faces)
    with pytest.raises(ModelFormatError, match=re.escape(f"{path}: key 'f'")):
        load_body_data(path)


def test_pkl_missing_key_names_file_and_key(model, tmp_path):
    d = official_pkl_dict(model, fake_chumpy())
    del d["J_regressor"]
    path = tmp_path / "model.pkl"
    write_py2_pickle(path, d)
    with pytest.raises(ModelFormatError, match=re.escape(f"{path}: key 'J_regressor': missing")):
        load_body_data(path)


@pytest.mark.parametrize("content", [
    b"this is not a zip archive at all",
    "truncated",
])
def test_corrupt_npz(model, tmp_path, content):
    path = tmp_path / "broken.npz"
    if content == "truncated":
        np.savez(path, **smplx_arrays(model))
        raw = path.read_bytes()
        path.write_bytes(raw[: len(raw) // 2])
    else:
        path.write_bytes(content)
    with pytest.raises(ModelFormatError, match=re.escape(str(path))):
        load_body_data(path)


def test_npz_object_array_is_refused(model, tmp_path):
    arrays = smplx_arrays(model)
    arrays["joint_names"] = np.array(model.joint_names, dtype=object)
    path = tmp_path / "objects.npz"
    np.savez(path, **arrays)
    with pytest.raises(ModelFormatError) as err:
        load_body_data(path)
    assert str(err.value).startswith(f"{path}: key 'joint_names'")
    assert "object array" in str(err.value)


def test_compact_npz_with_missing_csr_part(model, tmp_path):
    path = save_npz(model, tmp_path / "compact.npz", compact=True)
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files if k != "weights_csr_indptr"}
    np.savez(path, **arrays)
    with pytest.raises(ModelFormatError, match=re.escape(f"{path}: key 'weights_csr_indptr'")):
        load_body_data(path)


def test_bad_json_syntax_names_line_and_column(tmp_path):
    path = tmp_path / "model.json"
    path.write_text('{\n  "v_template": [[0, 0, 0],\n  oops\n}')
    with pytest.raises(ModelFormatError) as err:
        load_body_data(path)
    assert str(path) in str(err.value)
    assert "line 3 column 3" in str(err.value)


def test_unknown_suffix(model, tmp_path):
    path = tmp_path / "model.obj"
    path.write_text("v 0 0 0\n")
    with pytest.raises(ModelFormatError, match=re.escape(f"{path}: unknown body model file type")):
        load_body_data(path)


def test_missing_file(tmp_path):
    path = tmp_path / "nowhere.npz"
    with pytest.raises(FileNotFoundError) as err:
        load_body_data(path)
    assert str(path) in str(err.value)


def test_load_builtin_missing_says_how_to_rebuild(tmp_path, monkeypatch):
    monkeypatch.setattr(body_io, "builtin_path", lambda: tmp_path / "builtin_body.npz")
    with pytest.raises(FileNotFoundError, match="python -m tifusion.body.build_builtin"):
        load_builtin()


# ----------------------------------------------------------------------------------------------
# Atomic writes


@pytest.mark.parametrize("writer, patched", [(save_npz, "savez"), (save_json, "dump")])
def test_failed_save_leaves_previous_file_intact(model, tmp_path, monkeypatch, writer, patched):
    path = tmp_path / ("model.npz" if writer is save_npz else "model.json")
    writer(model, path)
    before = path.read_bytes()

    def savez_fails_midway(fh, **arrays):
        fh.write(b"PK\x03\x04partial")
        raise OSError("disk full")

    def dump_fails_midway(obj, fh, **kwargs):
        fh.write('{"v_template": [[0.0')
        raise OSError("disk full")

    if patched == "savez":
        monkeypatch.setattr(np, "savez", savez_fails_midway)
    else:
        monkeypatch.setattr(json, "dump", dump_fails_midway)
    model.v_template = model.v_template + 1.0
    with pytest.raises(OSError, match="disk full"):
        writer(model, path)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]


# ----------------------------------------------------------------------------------------------
# The CLI


@pytest.fixture
def model_file(model, tmp_path):
    path = tmp_path / "m.npz"
    np.savez(path, **smplx_arrays(model))
    return path


def test_cli_body_info(model, model_file, capsys):
    assert main(["body", "info", str(model_file)]) == 0
    out = capsys.readouterr().out
    assert re.search(rf"vertices N:\s+{N}\n", out)
    assert re.search(rf"joints K:\s+{K}\n", out)
    assert re.search(rf"shape components B:\s+{B}\n", out)
    assert f"pose blendshapes:   yes (P = {9 * (K - 1)})" in out
    assert re.search(r"\b3 arm\s+<- 1 spine", out)


def test_cli_body_info_json(model, model_file, capsys):
    assert main(["body", "info", str(model_file), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert (s["num_vertices"], s["num_joints"], s["num_betas"]) == (N, K, B)
    assert s["joint_regressor"]["nnz"] == model.J_regressor.nnz == 4 * K
    assert s["joint_regressor"]["min_per_joint"] == s["joint_regressor"]["max_per_joint"] == 4
    assert s["skinning_weights"]["max_influences"] == 2
    height = model.v_template[:, 1].max() - model.v_template[:, 1].min()
    assert abs(s["height_m"] - height) <= TOL_F64
    assert [j["parent"] for j in s["joints"]] == PARENTS.tolist()


@pytest.mark.parametrize("fmt", ["npz", "json"])
def test_cli_body_export(model, model_file, tmp_path, capsys, fmt):
    out = tmp_path / f"exported.{fmt}"
    assert main(["body", "export", "--model", str(model_file), "--out", str(out),
                 "--format", fmt]) == 0
    assert str(out) in capsys.readouterr().out
    assert_same_model(load_body_data(out), model, TOL_IO)


@pytest.mark.parametrize("argv_tail, fragment", [
    (["info", "{missing}"], "{missing}"),
    (["info", "{bad}"], "{bad}: key 'weights'"),
    (["frobnicate"], "invalid choice"),
    (["export"], "--out"),
])
def test_cli_errors_are_one_line(tmp_path, model, capsys, argv_tail, fragment):
    missing = tmp_path / "missing.npz"
    bad = _write("npz", tmp_path, model, _wrong_weights_shape)
    subst = {"missing": str(missing), "bad": str(bad)}
    argv = ["body"] + [a.format(**subst) for a in argv_tail]
    assert main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("tifusion: error: ")
    assert fragment.format(**subst) in lines[0]


def _run_module(*args, code=None):
    cmd = [sys.executable, "-m", "tifusion", *args] if code is None else [sys.executable, "-c", code]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


def test_python_m_tifusion_missing_file_exits_2_without_traceback(tmp_path):
    missing = tmp_path / "absent.pkl"
    proc = _run_module("body", "info", str(missing))
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines() == [f"tifusion: error: {missing}: no such body model file"]


def test_cli_body_commands_do_not_start_taichi(model_file):
    code = ("import tifusion, sys\n"
            "from tifusion.cli import main\n"
            f"rc = main(['body', 'info', {str(model_file)!r}])\n"
            "assert tifusion.current_arch() is None, 'Taichi was started'\n"
            "sys.exit(rc)\n")
    proc = _run_module(code=code)
    assert proc.returncode == 0, proc.stderr
    assert f"vertices N:         {N}" in proc.stdout


@pytest.mark.skipif(not builtin_path().is_file(), reason="builtin_body.npz not built")
def test_cli_body_info_builtin(capsys):
    assert main(["body", "info", "builtin"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("source:             builtin\n")
    data = load_builtin()
    assert re.search(rf"vertices N:\s+{data.num_vertices}\n", out)
