"""Vocabulary layouts: Chameleon ids, compact layout, verification against a tokenizer file (model/vocab.py)."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from doe_ros.errors import UserError
from doe_ros.model.text import write_chameleon_standin
from doe_ros.model.vocab import (VocabLayout, chameleon_layout, code_to_image_name, compact_layout,
                                 image_name_to_code, reserved_name)

CORPUS = ["A white car is parked on the left side of the road.", "The ego vehicle should keep its lane.",
          "Pedestrians are crossing ahead; slow down."] * 5


def test_chameleon_ids():
    v = chameleon_layout()
    assert (v.size, v.bos, v.pad, v.eos, v.eoi, v.boi, v.sep, v.img_newline) == (65536, 0, 1, 2, 8196, 8197, 8710, 8803)
    assert v.size_token(12) == 8816 and v.size_token(21) == 8825  # reference: 672x384 -> 8816, 8825
    assert (v.xy_start, v.xy_count, v.yaw_start, v.yaw_count) == (10504, 4000, 15004, 340)
    assert list(v.mask_ids()) == [14700, 14701, 14702, 14703, 14704]
    assert (v.boa, v.eoa) == (10004, 10005)
    assert v.image_code_ids[0] == 4 and v.image_code_ids[-1] == 8195 and v.n_image_codes == 8192
    assert VocabLayout.from_dict(json.loads(json.dumps(v.to_dict()))) == v
    assert chameleon_layout(boa=10010, eoa=10011).boa == 10010


def test_codes_ids_vectorised():
    v = chameleon_layout()
    codes = np.arange(8192).reshape(64, 128)
    ids = v.codes_to_ids(codes)
    assert ids.shape == (64, 128) and ids[0, 0] == 4 and ids[-1, -1] == 8195
    np.testing.assert_array_equal(v.ids_to_codes(ids), codes)
    t = torch.tensor([[0, 7], [8191, 3]])
    assert torch.equal(v.ids_to_codes(v.codes_to_ids(t)), t)
    mask = v.is_image_code(torch.tensor([0, 4, 8195, 8196, 70000, -1]))
    assert mask.tolist() == [False, True, True, False, False, False]
    assert v.is_image_code(np.array([3, 4])).tolist() == [False, True]
    with pytest.raises(ValueError, match="non-image"):
        v.ids_to_codes(np.array([4, 8710]))
    with pytest.raises(ValueError, match="codes"):
        v.codes_to_ids(np.array([8192]))


def test_compact_contiguous_and_disjoint():
    v = compact_layout(n_image_codes=1024, n_text=500, n_xy=4000, n_yaw=340, n_mask=5)
    blocks = sorted(v.ranges().values())
    pos = 0
    for start, count in blocks:
        assert start == pos, blocks  # no gap, no overlap
        pos += count
    assert pos == v.size
    assert v.n_image_codes == 1024 and v.ids_to_codes(np.array(v.image_code_ids)).tolist() == list(range(1024))
    assert VocabLayout.from_dict(v.to_dict()) == v
    padded = compact_layout(10, 10, pad_to=64)
    assert padded.size % 64 == 0 and padded.size >= sorted(padded.ranges().values())[-1][0]


def test_from_dict_rejects_unknown_keys():
    with pytest.raises(UserError, match="unknown keys"):
        VocabLayout.from_dict({**compact_layout(4, 4).to_dict(), "typo": 1})


def test_image_names():
    assert image_name_to_code(code_to_image_name(0)) == 0
    assert image_name_to_code("IMGIMGBCDZ") == 123
    assert reserved_name(8710) == "<reserved08706>"


def test_verifies_against_tokenizer_file(tmp_path):
    path = write_chameleon_standin(tmp_path / "text_tokenizer.json", CORPUS, vocab_size=300)
    v = chameleon_layout(path)
    assert dataclasses.replace(chameleon_layout(), text_start=v.text_start, text_count=v.text_count) == v
    assert v.image_code_ids == tuple(range(4, 8196))
    assert v.text_start == 16388 and v.text_count == 300  # the stand-in's BPE sits right after the reserved block
    assert v.sep == 8710


def test_image_mapping_from_names(tmp_path):
    path = write_chameleon_standin(tmp_path / "text_tokenizer.json", CORPUS, vocab_size=300)
    data = json.loads(path.read_text())
    vocab = data["model"]["vocab"]
    # swap the names of codes 0 and 1: the layout must follow the names, not "index + 4"
    a, b = code_to_image_name(0), code_to_image_name(1)
    vocab[a], vocab[b] = vocab[b], vocab[a]
    path.write_text(json.dumps(data))
    v = chameleon_layout(path)
    assert v.image_code_ids[:3] == (5, 4, 6)
    assert v.codes_to_ids(np.array([0, 1])).tolist() == [5, 4]


def test_wrong_special_id_is_a_clear_error(tmp_path):
    path = write_chameleon_standin(tmp_path / "text_tokenizer.json", CORPUS, vocab_size=300)
    data = json.loads(path.read_text())
    vocab = data["model"]["vocab"]
    vocab["<reserved08706>"], vocab["<reserved08707>"] = 8711, 8710
    path.write_text(json.dumps(data))
    with pytest.raises(UserError, match=r"<reserved08706> expected id 8710, file has 8711"):
        chameleon_layout(path)
    with pytest.raises(UserError, match="not found"):
        chameleon_layout(tmp_path / "missing.json")
