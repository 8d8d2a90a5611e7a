"""Description tokenizer: BPE + number tokens (doe_ros/model/text.py)."""

import pytest

from doe_ros.errors import UserError
from doe_ros.model.text import TextTokenizer, format_number, split_numbers, write_chameleon_standin
from doe_ros.model.vocab import chameleon_layout, compact_layout

CORPUS = [
    "A white car is parked on the left side of the road, 12 m ahead.",
    "The ego vehicle drives at 8.50 m/s and should keep its lane.",
    "Pedestrians are crossing at (3.20, -1.50); slow down and yield.",
    "A truck in the right lane is moving at 24 m/s, the traffic light ahead is green.",
    "Turn left at the intersection, then accelerate gently.",
] * 20


@pytest.fixture(scope="module")
def compact_tok():
    return TextTokenizer.train(CORPUS, vocab_size=400, layout=compact_layout(64, 600))


def _bpe_strings(tok, ids):
    return [tok.tokenizer.id_to_token(i - tok.offset) for i in ids if not tok.numbers.is_number(i)]


def test_split_numbers():
    parts = list(split_numbers("at (12.34, -1.50), 24 m/s; lane-3 car A1 5-10"))
    numbers = [v for _, v in parts if v is not None]
    assert numbers == [12.34, -1.5, 24.0, 3.0, 5.0, 10.0]  # "A1" keeps its digit, "5-10" is a range
    assert "".join(p for p, _ in parts) == "at (12.34, -1.50), 24 m/s; lane-3 car A1 5-10"


def test_format_number():
    values = (24.0, -3.0, 0.0, 12.34, -1.5, 0.02)
    assert [format_number(v) for v in values] == ["24", "-3", "0", "12.34", "-1.50", "0.02"]


def test_coordinates_round_trip_and_bpe_sees_no_digits(compact_tok):
    text = "A pedestrian at (12.34, -1.50) crosses; the car ahead drives at 24 m/s."
    ids = compact_tok.encode(text)
    assert compact_tok.decode(ids) == text
    lay = compact_tok.layout
    assert compact_tok.decode([lay.bos, *ids, lay.sep, lay.image_code_ids[0]]) == text
    nums = [compact_tok.numbers.number_value(i) for i in ids if compact_tok.numbers.is_number(i)]
    assert nums == [12.34, -1.5, 24.0]
    pieces = "".join(_bpe_strings(compact_tok, ids))
    assert not any(c.isdigit() for c in pieces)
    assert all(lay.text_start <= i < lay.text_start + lay.text_count or compact_tok.numbers.is_number(i) for i in ids)


def test_numbers_round_trip(compact_tok):
    for text in ["0", "-20", "59.98", "0.02", "-0.04 and 7", "speed 13.58 m/s, gap 40 m"]:
        assert compact_tok.decode(compact_tok.encode(text)) == text
    # non-canonical spellings come back canonical and rounded to the 0.02 grid
    assert compact_tok.decode(compact_tok.encode("1.5 and 3.00 and 2.011")) == "1.50 and 3 and 2.02"
    assert compact_tok.clip_count == 0
    assert compact_tok.decode(compact_tok.encode("at 100 m")) == "at 59.98 m"
    assert compact_tok.clip_count == 1


def test_trained_bpe_merges_and_fits_layout(compact_tok):
    assert 256 < compact_tok.bpe_size <= 400
    ids = compact_tok.encode("the traffic light ahead is green")
    assert len(ids) < len("the traffic light ahead is green") / 2  # merges learned from the corpus
    assert compact_tok.decode(ids) == "the traffic light ahead is green"
    # unseen characters still encode (byte-level) and decode exactly
    assert compact_tok.decode(compact_tok.encode("Zürich é ✓")) == "Zürich é ✓"
    with pytest.raises(ValueError, match="vocab_size"):
        TextTokenizer.train(CORPUS, vocab_size=700, layout=compact_layout(64, 600))


def test_save_load(compact_tok, tmp_path):
    compact_tok.save(tmp_path)
    back = TextTokenizer.load(tmp_path, compact_tok.layout)
    text = "Stop at (1.00, 2.30) now."
    assert back.encode(text) == compact_tok.encode(text) and back.decode(back.encode(text)) == "Stop at (1, 2.30) now."
    with pytest.raises(UserError, match="does not fit"):
        TextTokenizer.load(tmp_path, compact_layout(64, 300))
    with pytest.raises(UserError, match="missing"):
        TextTokenizer.load(tmp_path / "nope", compact_tok.layout)


def test_chameleon_standin(tmp_path):
    path = write_chameleon_standin(tmp_path / "text_tokenizer.json", CORPUS, vocab_size=300)
    layout = chameleon_layout(path)
    tok = TextTokenizer.from_chameleon(path, layout)
    text = "The truck at (12.34, -1.50) moves at 24 m/s."
    ids = tok.encode(text)
    assert tok.decode(ids) == text
    assert 10504 + 1617 in ids  # 12.34 m: round((12.34 + 20) * 50) + 10504 (reference 'Implications' 6)
    assert all(i >= layout.text_start or 10504 <= i < 14504 for i in ids)
    # structural ids around a description (SEP, BOA, masks, image codes) never leak into the text
    assert tok.decode([layout.bos] + ids + [layout.sep, layout.boa, 14700, 4, layout.eoa]) == text
