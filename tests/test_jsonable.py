"""jsonable: the one JSON coercion of reports, results, manifests and rig metadata."""

import json
from pathlib import Path

import numpy as np
import pytest

from hsis_nlp.jsonable import NotJSON, jsonable


def test_numpy_values_become_python_ones():
    got = jsonable({"i": np.int64(3), "f": np.float32(0.5), "b": np.bool_(True),
                    "a": np.arange(3), 4: (1, Path("x/y"))})
    assert got == {"i": 3, "f": 0.5, "b": True, "a": [0, 1, 2], "4": [1, "x/y"]}
    assert type(got["i"]) is int and type(got["b"]) is bool
    json.dumps(got)


def test_strict_refuses_what_has_no_json_form_and_lenient_writes_its_text():
    with pytest.raises(NotJSON) as err:
        jsonable({"k": [object]}, strict=True)
    assert err.value.value is object
    assert jsonable({"k": object}) == {"k": str(object)}


def test_versions_name_the_libraries():
    from hsis_nlp import __version__
    from hsis_nlp.versions import versions

    v = versions()
    assert v["hsis_nlp"] == __version__ and v["numpy"] == np.__version__
    import casadi

    assert v["casadi"] == casadi.__version__
