"""Caption metrics: BLEU-1..4, ROUGE-L and CIDEr-D derived by hand on a tiny corpus; METEOR with Java."""

from __future__ import annotations

import math

import pytest

from doe_ros.eval.metrics.captions import caption_scores, java_available, simple_tokenize

PRED = {"a": "The car ahead is slow.", "b": "A truck on the left lane"}
REFS = {"a": ["the car ahead is slow"], "b": ["a truck in the left lane"]}


def test_simple_tokenizer_mimics_ptb():
    # PTB (lower-cased, punctuation dropped) gives "the car ahead is 12.5 m away slow-down it 's 3 m/s".
    assert simple_tokenize("The car, ahead is 12.5 m away; slow-down! It's 3 m/s.") == \
        "the car ahead is 12.5 m away slow-down it 's 3 m/s"
    assert simple_tokenize("Don't stop") == "do n't stop"


def test_bleu_rouge_cider_by_hand():
    s = caption_scores(PRED, REFS, tokenizer="simple", meteor=False)
    assert s["tokenizer"] == "simple" and s["num_samples"] == 2
    # BLEU is corpus-level (pycocoevalcap `closest`): a is identical (5 tokens), b differs in one word (6).
    # matched/guessed n-grams: 1: (5+5)/(5+6); 2: (4+3)/(4+5); 3: (3+1)/(3+4); 4: (2+0)/(2+3); no brevity penalty.
    p = [10 / 11, 7 / 9, 4 / 7, 2 / 5]
    for n in range(1, 5):
        assert s[f"BLEU-{n}"] == pytest.approx(math.prod(p[:n]) ** (1 / n), rel=1e-6)
    # ROUGE-L (beta 1.2): a = 1; b: LCS 5 of 6 both ways, P = R = 5/6 -> F = 5/6.
    assert s["ROUGE-L"] == pytest.approx((1 + 5 / 6) / 2)
    # CIDEr-D with 2 documents: idf = log(2) - log(max(1, df)). "the" is in both refs -> weight 0; every
    # other n-gram (and the unseen "on", df 0 -> max(1, 0)) weighs log 2. a: cos = 1 for n = 1..4 -> 10.
    # b: clipped cosine per n: 1-grams 4/5 (a, truck, left, lane of 5 weighted), 2-grams 3/5, 3-grams 1/4,
    # 4-grams 0; equal lengths -> no penalty; mean x10 = 10 * 1.65 / 4 = 4.125. Corpus: (10 + 4.125) / 2.
    assert s["CIDEr-D"] == pytest.approx(7.0625)
    assert s["skipped"] == {"METEOR": "disabled by the caller"}


def test_identity_and_single_sample_cider_skip():
    s = caption_scores({"x": "the ego keeps its lane at 20 m/s"}, {"x": ["the ego keeps its lane at 20 m/s"]},
                       tokenizer="simple", meteor=False)
    assert s["BLEU-4"] == pytest.approx(1.0) and s["ROUGE-L"] == pytest.approx(1.0)
    assert "CIDEr-D" not in s and "IDF" in s["skipped"]["CIDEr-D"]
    with pytest.raises(ValueError):
        caption_scores({"x": "a"}, {"y": ["a"]}, tokenizer="simple")


def test_without_java_falls_back_and_says_so(monkeypatch, tmp_path):
    monkeypatch.setenv("PATH", str(tmp_path))  # an empty folder: no `java` to find
    assert not java_available()
    s = caption_scores(PRED, REFS)
    assert s["tokenizer"] == "simple" and "METEOR" not in s
    assert "java" in s["skipped"]["METEOR"]
    assert s["CIDEr-D"] == pytest.approx(7.0625)  # same tokens as the simple-tokenizer case above
    with pytest.raises(ValueError, match="java"):
        caption_scores(PRED, REFS, tokenizer="ptb")


@pytest.mark.skipif(not java_available(), reason="`java` not on PATH: PTBTokenizer and METEOR 1.5 need a JVM")
def test_ptb_and_meteor_with_java():
    # One caption_scores call: one ~8 s METEOR JVM start for the whole file.
    pred = {"a": REFS["a"][0], "b": REFS["b"][0], "c": "a bus is parked on the right"}
    refs = {**REFS, "c": ["the ego vehicle keeps its lane"]}
    s = caption_scores(pred, refs)
    assert s["tokenizer"] == "ptb" and s["meteor_variant"].startswith("meteor-1.5 jar")
    assert s["skipped"] == {}
    each = s["per_sample"]
    # Identical text scores 1 on every metric; "c" shares no content word (only "the"/"a" style tokens).
    for key in ("a", "b"):
        assert each[key]["METEOR"] == pytest.approx(1.0)
        assert each[key]["ROUGE-L"] == pytest.approx(1.0) and each[key]["BLEU-4"] == pytest.approx(1.0)
    assert each["c"]["METEOR"] < 0.3
    # ROUGE-L of c by hand: LCS("a bus is parked on the right", "the ego vehicle keeps its lane") = 1 ("the"):
    # P = 1/7, R = 1/6, F = (1 + 1.44) P R / (R + 1.44 P).
    p, r = 1 / 7, 1 / 6
    assert each["c"]["ROUGE-L"] == pytest.approx(2.44 * p * r / (r + 1.44 * p))
    assert each["c"]["METEOR"] < s["METEOR"] < 1.0
