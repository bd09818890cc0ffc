import numpy as np
import pytest

from agentic_vla.errors import ConfigError
from agentic_vla.text_encoder import ENCODER_DIR_ENV, get_text_encoder, resolve_text_encoder_path


def test_default_encoder_is_normalised_cached_and_shared():
    encoder = get_text_encoder()
    assert encoder is get_text_encoder("all-MiniLM-L6-v2")
    assert encoder.name == "all-MiniLM-L6-v2" and encoder.dim == 384
    texts = ["put the bowl on the plate", "place the bowl onto the plate", "open the top drawer"]
    vectors = encoder.encode(texts)
    assert vectors.shape == (3, 384) and vectors.dtype == np.float32
    assert np.allclose(np.linalg.norm(vectors, axis=1), 1.0, atol=1e-5)
    assert vectors[0] @ vectors[1] > 0.9 > 0.5 > vectors[0] @ vectors[2]

    def fail(*args, **kwargs):
        raise AssertionError("a cached string reached the model")

    encoder._model.encode = fail  # instance attribute: only this call is patched
    try:
        assert np.array_equal(encoder.encode(texts[::-1]), vectors[::-1])
    finally:
        del encoder._model.encode
    assert encoder.encode([]).shape == (0, 384)


def test_encoder_from_a_named_local_folder(tmp_path, monkeypatch):
    (tmp_path / "my-encoder").symlink_to(resolve_text_encoder_path("all-MiniLM-L6-v2"))
    monkeypatch.setenv(ENCODER_DIR_ENV, str(tmp_path))
    assert resolve_text_encoder_path("my-encoder") == (tmp_path / "my-encoder").resolve()


def test_unknown_encoder_is_a_clear_error():
    with pytest.raises(ConfigError, match="Unknown text encoder 'no-such-model'"):
        get_text_encoder("no-such-model")
