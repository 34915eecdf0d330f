"""Tokenizers and prompt encoding."""
import logging

import pytest
import torch

from mambatrack_ros.model import build_model, get_preset
from mambatrack_ros.model.tokenizer import ByteTokenizer, make_tokenizer


def test_gpt_neox_tokenizer_hello_world(shared_data):
    pytest.importorskip("tokenizers")
    path = shared_data / "models/gpt_neox_20b_tokenizer/tokenizer.json"
    if not path.is_file():
        pytest.skip(f"{path} not found")
    tok = make_tokenizer("gpt-neox-20b", str(path))
    assert tok.name == "gpt-neox-20b"
    assert tok.encode("Hello world") == [12092, 1533]


def test_missing_gpt_neox_file_warns_and_falls_back(tmp_path, caplog, monkeypatch):
    monkeypatch.delenv("MAMBATRACK_TOKENIZER_JSON", raising=False)
    with caplog.at_level(logging.WARNING, logger="mambatrack_ros.model.tokenizer"):
        tok = make_tokenizer("gpt-neox-20b", str(tmp_path / "absent.json"))
    assert tok.name == "byte"
    assert "NOT mean what they meant in training" in caplog.text


def test_byte_tokenizer_and_its_vocab_check():
    assert ByteTokenizer().encode("né") == [110, 195, 169]
    with pytest.raises(ValueError, match="lm_vocab >= 256"):
        make_tokenizer("byte", vocab_size=100)


# small crops: no 8x8 template map for the ban aid or box branch
SMALL_TINY = get_preset("tiny").replace(depth=1, template_size=32, search_size=64, match="pixelwise", box="center")


def test_prompt_feature_depends_on_text_and_batches_match_single():
    torch.manual_seed(0)
    model = build_model(SMALL_TINY).eval()
    with torch.no_grad():
        car = model.encode_prompt("a white car on the road")
        person = model.encode_prompt("person")
        empty = model.encode_prompt("")
        ids, lengths = model.tokenize(["person", "a white car on the road"])
        batch = model.encode_text(ids, lengths)
    assert car.shape == (1, 96) and empty.shape == (1, 96)
    assert not torch.allclose(car, person)
    torch.testing.assert_close(batch[0:1], person, atol=1e-5, rtol=1e-4)  # padding does not leak in
    torch.testing.assert_close(batch[1:2], car, atol=1e-5, rtol=1e-4)


def test_out_of_range_token_ids_are_refused():
    model = build_model(SMALL_TINY)
    with pytest.raises(ValueError, match="token_ids out of range"):
        model.encode_text(torch.tensor([[5, 300]]))
