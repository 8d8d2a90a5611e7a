"""Description/VQA text metrics: BLEU-1..4, ROUGE-L, CIDEr-D (pycocoevalcap scorers) and METEOR (Meteor 1.5 jar).

Conventions (reference/eval_conventions.md 2.2 and 4):

- Scorers are pycocoevalcap 1.2's pure-Python ones. BLEU is the corpus-level `BleuScorer(option="closest")`;
  ROUGE-L is the per-sample LCS F-measure with beta = 1.2, averaged; CIDEr is pycocoevalcap's `Cider`, which
  is CIDEr-D (clipped n-gram counts, Gaussian length penalty sigma = 6, x10 — see its `cider_scorer.py`).
- CIDEr needs a corpus: its IDF is computed over the references of the evaluated set, so it depends on the
  whole test set and "is 0 on a corpus of one sample"; below `MIN_CIDER_SAMPLES` it is skipped with a reason.
- METEOR is pycocoevalcap's `meteor-1.5.jar` (`java -jar -Xmx2G`, needs `java` on PATH, nothing is
  downloaded). It is not the HuggingFace/NLTK METEOR that Doe-1's `inference/metrics.py` calls, so the two
  are not comparable; the output's `meteor_variant` says which produced the number.
- Tokenisation: pycocoevalcap's `PTBTokenizer` (Stanford CoreNLP jar, lower-cased, punctuation removed) when
  `java` is on PATH, else `simple_tokenize` below; the output's `tokenizer` says which.
"""

from __future__ import annotations

import re
import shutil

from pycocoevalcap.bleu.bleu import Bleu
from pycocoevalcap.cider.cider import Cider
from pycocoevalcap.rouge.rouge import Rouge

MIN_CIDER_SAMPLES = 2  # with one sample every n-gram has df = N, so IDF = log(N/df) = 0 everywhere
METEOR_VARIANT = "meteor-1.5 jar (pycocoevalcap)"

# PTB splits clitics off ("it's" -> "it 's", "don't" -> "do n't").
_CLITICS = ((re.compile(r"(\w)n't\b"), r"\1 n't"), (re.compile(r"(\w)'(s|re|ve|ll|d|m)\b"), r"\1 '\2"))
# Decimal numbers stay whole (PTB keeps "12.5"); words keep inner hyphens/slashes ("slow-down", "m/s").
_SIMPLE_TOKEN = re.compile(r"n't|'[a-z]+|[+-]?\d+(?:\.\d+)?|[a-z0-9]+(?:[-/][a-z0-9]+)*|\S")


def simple_tokenize(text: str) -> str:
    """Java-free stand-in for PTBTokenizer: lower-case, split clitics, drop punctuation tokens."""
    text = text.lower().replace("\n", " ")
    for pattern, repl in _CLITICS:
        text = pattern.sub(repl, text)
    # PTB's wrapper drops its punctuation list; we drop every token without a letter or digit.
    return " ".join(t for t in _SIMPLE_TOKEN.findall(text) if re.search(r"[a-z0-9]", t))


def java_available() -> bool:
    """Whether a `java` executable is on PATH (PTBTokenizer and METEOR need it)."""
    return shutil.which("java") is not None


def _tokenize(texts: dict[str, list[str]], use_ptb: bool) -> dict[str, list[str]]:
    """Tokenise every string of {id: [str, ...]} with PTB (Java) or the simple tokenizer."""
    if use_ptb:
        from pycocoevalcap.tokenizer.ptbtokenizer import PTBTokenizer

        return PTBTokenizer().tokenize({k: [{"caption": c} for c in v] for k, v in texts.items()})
    return {k: [simple_tokenize(c) for c in v] for k, v in texts.items()}


def _meteor(gts: dict[str, list[str]], res: dict[str, list[str]]) -> tuple[float, list[float]]:
    """Corpus and per-sample METEOR from the bundled Meteor 1.5 jar; the JVM is stopped before returning."""
    from pycocoevalcap.meteor.meteor import Meteor

    scorer = Meteor()
    try:
        score, scores = scorer.compute_score(gts, res)
    finally:
        # pycocoevalcap stops the JVM only in __del__; do it now so no java process outlives the call
        # (its __del__ repeats these steps harmlessly on the finished process).
        with scorer.lock:
            scorer.meteor_p.stdin.close()
            scorer.meteor_p.kill()
            scorer.meteor_p.wait()
    return float(score), [float(v) for v in scores]


def caption_scores(predictions: dict, references: dict, tokenizer: str = "auto",
                   meteor: bool = True) -> dict:
    """Score {id: text} against {id: [references]}: corpus metrics, `per_sample`, `skipped` {metric: reason}."""
    if set(predictions) != set(references):
        missing = sorted(map(str, set(references) ^ set(predictions)))[:5]
        raise ValueError(f"predictions and references must have the same ids; differing ids include {missing}")
    if not predictions:
        raise ValueError("caption_scores needs at least one sample")
    if tokenizer not in ("auto", "ptb", "simple"):
        raise ValueError(f"tokenizer must be 'auto', 'ptb' or 'simple', got {tokenizer!r}")
    has_java = java_available()
    if tokenizer == "ptb" and not has_java:
        raise ValueError("tokenizer='ptb' needs `java` on PATH (pycocoevalcap's Stanford CoreNLP jar)")
    use_ptb = tokenizer == "ptb" or (tokenizer == "auto" and has_java)

    keys = [str(k) for k in predictions]
    res_raw = {str(k): [str(v)] for k, v in predictions.items()}
    gts_raw = {}
    for k, refs in references.items():
        refs = [refs] if isinstance(refs, str) else list(refs)
        if not refs:
            raise ValueError(f"sample {k!r} has no reference text")
        gts_raw[str(k)] = [str(r) for r in refs]
    res, gts = _tokenize(res_raw, use_ptb), _tokenize(gts_raw, use_ptb)
    res = {k: res[k] for k in keys}
    gts = {k: gts[k] for k in keys}

    out: dict = {"num_samples": len(keys), "tokenizer": "ptb" if use_ptb else "simple", "skipped": {}}
    per_sample: dict[str, dict[str, float]] = {k: {} for k in keys}
    bleu, bleu_each = Bleu(4).compute_score(gts, res, verbose=0)
    for n, value in enumerate(bleu, start=1):
        out[f"BLEU-{n}"] = float(value)
    rouge, rouge_each = Rouge().compute_score(gts, res)
    out["ROUGE-L"] = float(rouge)
    each = {"BLEU-4": bleu_each[3], "ROUGE-L": rouge_each}
    if len(keys) >= MIN_CIDER_SAMPLES:
        cider, each["CIDEr-D"] = Cider().compute_score(gts, res)
        out["CIDEr-D"] = float(cider)
        out["cider_idf"] = f"document frequencies from the references of these {len(keys)} samples"
    else:
        out["skipped"]["CIDEr-D"] = (f"needs at least {MIN_CIDER_SAMPLES} samples: its IDF is computed over the "
                                     "evaluated corpus and is 0 for a single sample")
    if not meteor:
        out["skipped"]["METEOR"] = "disabled by the caller"
    elif not has_java:
        out["skipped"]["METEOR"] = "`java` not found on PATH (pycocoevalcap's meteor-1.5.jar needs a JVM)"
    else:
        out["METEOR"], each["METEOR"] = _meteor(gts, res)
        out["meteor_variant"] = METEOR_VARIANT
    for metric, values in each.items():
        for k, v in zip(keys, values):
            per_sample[k][metric] = float(v)
    # Per-sample values for finding bad cases; corpus BLEU is not their mean (pycocoevalcap pools n-gram counts).
    out["per_sample"] = per_sample
    return out
