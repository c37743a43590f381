"""A corrupt artifact is refused by its reader with the file's path and what was expected,
never with a bare library error (issue 21): a truncated predictor, a broken ARX model."""

from __future__ import annotations

import pytest

from mixedplatoon.arx import ArxModel
from mixedplatoon.gp_predict import GPPredictor


@pytest.mark.parametrize("content", [b"PK\x03\x04 truncated", b"", b"not a zip file"])
def test_a_truncated_predictor_is_named(tmp_path, content):
    path = tmp_path / "sparse.npz"
    path.write_bytes(content)
    with pytest.raises(ValueError, match=rf"^{path}: not a readable exported GP predictor"):
        GPPredictor.from_npz(path)


@pytest.mark.parametrize("content", ['{"dt": 0.25, "c": [1, 2', '{"dt": 0.25}', "[]", ""])
def test_a_broken_arx_model_is_named(tmp_path, content):
    path = tmp_path / "arx.json"
    path.write_text(content)
    with pytest.raises(ValueError, match=rf"^{path}: not a readable ARX model"):
        ArxModel.read(path)
