"""Issue 10, point 7: mutated mesh files and problem manifests load or get the project's error.

hypothesis mutates small valid OBJ, PLY, OFF files and a problem manifest
(and its NPZ): byte flips, truncation, swapped, deleted or repeated lines,
numbers replaced by huge, NaN, infinite, negative or out-of-range values.
Every outcome must be a correct load (finite (N, 3) vertices, faces indexing
them) or an :class:`~hsis_nlp.errors.HsisError` with a message; any other
exception, or an example slower than the deadline, fails. The examples are
derandomised and bounded, so that the test is the same in every run and
takes well under a minute.
"""

import json
import re
import shutil
import tempfile
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, example, given, settings, strategies as st

from hsis_nlp.errors import HsisError
from hsis_nlp.mesh import load_mesh
from hsis_nlp.problem_file import load_problem

PROBLEMS = Path(__file__).resolve().parents[1] / "problems"

FUZZ = settings(max_examples=60, deadline=10_000, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow])

OBJ = b"""# a square pyramid
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
v 0.5 0.5 1
vn 0 0 1
f 1 2 5
f 2 3 5
f 3 4 5
f 4 1 5
f 1 3 2
f 1 4 3
"""

PLY = b"""ply
format ascii 1.0
comment a tetrahedron
element vertex 4
property float x
property float y
property float z
element face 4
property list uchar int vertex_indices
end_header
0 0 0
1 0 0
0 1 0
0 0 1
3 0 2 1
3 0 1 3
3 0 3 2
3 1 2 3
"""

OFF = b"""OFF
# a tetrahedron
4 4 6
0 0 0
1 0 0
0 1 0
0 0 1
3 0 2 1
3 0 1 3
3 0 3 2
3 1 2 3
"""

SEEDS = {".obj": OBJ, ".ply": PLY, ".off": OFF}

#: what a number may be replaced by
NUMBERS = [b"1e308", b"-1e308", b"1e400", b"nan", b"NaN", b"inf", b"-inf", b"-1", b"0",
           b"99999999999999999999", b"4294967296", b"2.5", b"1e-320", b"", b"x", b"0x10",
           b"1/2/3", b"-0"]


@st.composite
def mutated(draw, data):
    """``data`` after 1-3 random edits."""
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["flip", "truncate", "swap", "delete", "repeat", "number",
                                   "insert"]))
        lines = data.split(b"\n")
        if op == "flip" and data:
            i = draw(st.integers(0, len(data) - 1))
            data = data[:i] + bytes([draw(st.integers(0, 255))]) + data[i + 1:]
        elif op == "truncate":
            data = data[:draw(st.integers(0, len(data)))]
        elif op == "swap" and len(lines) > 1:
            i, j = draw(st.integers(0, len(lines) - 1)), draw(st.integers(0, len(lines) - 1))
            lines[i], lines[j] = lines[j], lines[i]
            data = b"\n".join(lines)
        elif op == "delete" and lines:
            del lines[draw(st.integers(0, len(lines) - 1))]
            data = b"\n".join(lines)
        elif op == "repeat" and lines:
            i = draw(st.integers(0, len(lines) - 1))
            lines.insert(i, lines[i])
            data = b"\n".join(lines)
        elif op == "number":
            spans = [m.span() for m in re.finditer(rb"-?[0-9][0-9.eE+-]*", data)]
            if spans:
                a, b = spans[draw(st.integers(0, len(spans) - 1))]
                data = data[:a] + draw(st.sampled_from(NUMBERS)) + data[b:]
        elif op == "insert":
            i = draw(st.integers(0, len(data)))
            data = data[:i] + draw(st.binary(min_size=1, max_size=8)) + data[i:]
    return data


def _check_mesh_outcome(path):
    try:
        V, F = load_mesh(path)[:2]
    except HsisError as exc:
        assert str(exc).strip(), "an HsisError without a message"
        return "refused"
    V, F = np.asarray(V), np.asarray(F)
    assert V.ndim == 2 and V.shape[1] == 3 and V.shape[0] > 0
    assert np.isfinite(V).all()
    assert F.ndim == 2 and F.shape[1] == 3 and F.dtype.kind in "iu"
    assert F.size == 0 or (F.min() >= 0 and F.max() < V.shape[0])
    return "loaded"


def test_the_seeds_load():
    with tempfile.TemporaryDirectory() as d:
        for suffix, data in SEEDS.items():
            p = Path(d) / f"seed{suffix}"
            p.write_bytes(data)
            assert _check_mesh_outcome(p) == "loaded", suffix


@FUZZ
# found by this test (kept as regressions): an index beyond int64, a huge count, NaN
@example((".obj", OBJ.replace(b"f 1 2 5", b"f 99999999999999999999 2 5")))
@example((".off", OFF.replace(b"4 4 6", b"99999999999999999999 4 6")))
@example((".ply", PLY.replace(b"0 0 1\n3", b"nan 0 1\n3")))
@given(st.sampled_from(sorted(SEEDS)).flatmap(
    lambda s: st.tuples(st.just(s), mutated(SEEDS[s]))))
def test_mutated_meshes(case):
    suffix, data = case
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / f"mesh{suffix}"
        p.write_bytes(data)
        _check_mesh_outcome(p)


MANIFEST = (PROBLEMS / "tube-h3-weights.json").read_bytes()
NPZ = (PROBLEMS / "tube-h3-weights.npz").read_bytes()

#: JSON values a manifest entry may be replaced by
JSON_VALUES = [None, -1, 0, 2 ** 63, 1e308, float("nan"), float("inf"), "", "x" * 300,
               "../../../etc/passwd", "/etc/passwd", [], {}, [1, 2], {"a": 1}, True,
               "tube-h3-weights.json"]


@st.composite
def mutated_manifest(draw):
    """A manifest edited as JSON (an entry replaced or removed) or as bytes."""
    if draw(st.booleans()):
        return draw(mutated(MANIFEST)), None
    m = json.loads(MANIFEST)
    for _ in range(draw(st.integers(1, 2))):
        # a path to a nested entry: top level, an array's field, a size field
        where = draw(st.sampled_from(["top", "array", "size", "options"]))
        if where == "top":
            key, parent = draw(st.sampled_from(sorted(m))), m
        elif where == "array" and isinstance(m.get("arrays"), dict) and m["arrays"]:
            name = draw(st.sampled_from(sorted(m["arrays"])))
            parent = m["arrays"][name]
            if not isinstance(parent, dict) or not parent:
                continue
            key = draw(st.sampled_from(sorted(parent)))
        elif where == "size" and isinstance(m.get("size"), dict) and m["size"]:
            parent = m["size"]
            key = draw(st.sampled_from(sorted(parent)))
        elif where == "options" and isinstance(m.get("options"), dict) and m["options"]:
            parent = m["options"]
            key = draw(st.sampled_from(sorted(parent)))
        else:
            continue
        if draw(st.integers(0, 4)) == 0:
            del parent[key]
        else:
            parent[key] = draw(st.sampled_from(JSON_VALUES))
    npz_edit = None
    if draw(st.integers(0, 3)) == 0:  # and sometimes a damaged NPZ: (offset, truncate?)
        npz_edit = (draw(st.integers(0, len(NPZ) - 1)), draw(st.booleans()))
    return json.dumps(m, allow_nan=True).encode(), npz_edit


def _npz(edit):
    if edit is None:
        return NPZ
    i, truncate = edit
    return NPZ[:i] if truncate else NPZ[:i] + bytes([NPZ[i] ^ 0xFF]) + NPZ[i + 1:]


def test_the_manifest_seed_loads():
    with tempfile.TemporaryDirectory() as d:
        for ext in (".json", ".npz"):
            shutil.copy(PROBLEMS / f"tube-h3-weights{ext}", d)
        assert load_problem(Path(d) / "tube-h3-weights.json").n > 0


@FUZZ
# found by this test (kept as regressions): a flipped byte inside the deflate stream
# (zlib.error), an array entry's shape set to null, the npz entry outside the folder
@example((MANIFEST, (65, False)))
@example((MANIFEST.replace(b'"shape": [2, 92, 3]', b'"shape": null'), None))
@example((MANIFEST.replace(b'"npz": "tube-h3-weights.npz"', b'"npz": "../../etc/passwd"'), None))
@given(mutated_manifest())
def test_mutated_problem_files(case):
    manifest, npz_edit = case
    with tempfile.TemporaryDirectory() as d:
        (Path(d) / "tube-h3-weights.json").write_bytes(manifest)
        (Path(d) / "tube-h3-weights.npz").write_bytes(_npz(npz_edit))
        try:
            problem = load_problem(Path(d) / "tube-h3-weights.json")
        except HsisError as exc:
            assert str(exc).strip()
            return
        assert problem.x0.shape == (problem.n,) and np.isfinite(problem.x0).all()
