"""rimeo_ppl.jsonio: tensors and arrays as JSON data, strict refusal, atomic JSON files."""

import json

import numpy as np
import pytest
import torch

from rimeo_ppl.jsonio import json_ready, write_json


def test_json_ready_turns_arrays_into_lists_and_strict_refuses_objects():
    d = {"a": torch.tensor([[1.0, 2.5]]), "b": np.arange(3), "c": "x", "d": None}
    assert json_ready(d) == {"a": [[1.0, 2.5]], "b": [0, 1, 2], "c": "x", "d": None}
    obj = object()
    assert json_ready({"o": obj})["o"] is obj  # kept as it is (a config digest names it)
    with pytest.raises(TypeError):
        json_ready({"o": obj}, strict=True)


def test_write_json_round_trips_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "sub" / "x.json"
    write_json(path, {"v": 0.1 + 0.2, "l": [1, None]})
    assert json.loads(path.read_text()) == {"v": 0.1 + 0.2, "l": [1, None]}
    assert path.read_text() == json.dumps({"v": 0.1 + 0.2, "l": [1, None]}, indent=1)
    assert [p.name for p in path.parent.iterdir()] == ["x.json"]
