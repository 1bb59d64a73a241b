"""Machinery, not the thesis: the text tokenizers, BART's byte-level BPE (read from a tokenizer folder) and the
tiny presets' word tokenizer; both give <s> text </s> right-padded with <pad>. The BPE pre-tokenizer uses Python `re`
classes for GPT-2's \\p{L} / \\p{N} (the same on ASCII/Latin text)."""
import json
import math
import os
import pathlib
import re

import torch


def pad_batch(seqs, max_len, pad_id):
    out = torch.full((len(seqs), max_len), pad_id, dtype=torch.long)
    for i, s in enumerate(seqs):
        out[i, :len(s)] = torch.tensor(s, dtype=torch.long)
    return out                                                       # (B, max_len), right padding


def _bytes_to_unicode():
    """GPT-2 byte-level alphabet: printable bytes map to themselves, the rest to 256 + n, in byte order."""
    keep = set(range(ord("!"), ord("~") + 1)) | set(range(0xA1, 0xAD)) | set(range(0xAE, 0x100))
    others = iter(range(256, 512))
    return {b: chr(b) if b in keep else chr(next(others)) for b in range(256)}


# GPT-2/BART pre-tokenizer; [^\W\d_] = letters, \d = digits (Python stand-ins for \p{L}, \p{N})
_PRETOKENIZE = re.compile(r"""'s|'t|'re|'ve|'m|'ll|'d| ?[^\W\d_]+| ?\d+| ?(?:[^\s\w]|_)+|\s+(?!\S)|\s+""")


class BartTokenizer:
    """Byte-level BPE of BART/Florence-2 (facebook/bart-large ids): <s> text </s>, right-padded with <pad> (1)."""

    def __init__(self, vocab, merges):
        self.vocab = dict(vocab)
        self.ranks = {tuple(m): i for i, m in enumerate(merges)}
        self.byte_map = _bytes_to_unicode()
        self.bos, self.pad = self.vocab.get("<s>", 0), self.vocab.get("<pad>", 1)
        self.eos, self.unk = self.vocab.get("</s>", 2), self.vocab.get("<unk>", 3)
        self.cache = {}

    @staticmethod
    def from_folder(path):
        vj, mt, tj = (os.path.join(path, f) for f in ("vocab.json", "merges.txt", "tokenizer.json"))
        if os.path.exists(vj) and os.path.exists(mt):
            merges = pathlib.Path(mt).read_text(encoding="utf-8").split("\n")
            return BartTokenizer(json.loads(pathlib.Path(vj).read_text(encoding="utf-8")),
                                 [ln.split() for ln in merges if ln.strip() and not ln.startswith("#version")])
        if not os.path.exists(tj):
            raise FileNotFoundError(f"{path}: no vocab.json + merges.txt and no tokenizer.json; point to the "
                                    f"checkpoint's tokenizer folder (e.g. a local copy of facebook/bart-large)")
        tok = json.loads(pathlib.Path(tj).read_text(encoding="utf-8"))
        model = tok.get("model", {})
        if model.get("type") != "BPE":
            raise ValueError(f"{tj}: model type {model.get('type')!r} is not BPE; expected a BART tokenizer")
        vocab = dict(model["vocab"])
        for added in tok.get("added_tokens", []):
            vocab.setdefault(added["content"], added["id"])
        return BartTokenizer(vocab, [m.split(" ") if isinstance(m, str) else m for m in model["merges"]])

    def _bpe(self, word):
        if word not in self.cache:
            parts = list(word)
            while len(parts) > 1:                # merge every occurrence of the best-ranked pair, until none ranks
                rank, i = min((self.ranks.get(pair, math.inf), i) for i, pair in enumerate(zip(parts, parts[1:])))
                if rank == math.inf:
                    break
                a, b = parts[i], parts[i + 1]
                merged, i = [], 0
                while i < len(parts):
                    pair = i + 1 < len(parts) and parts[i] == a and parts[i + 1] == b
                    merged.append(a + b if pair else parts[i])
                    i += 2 if pair else 1
                parts = merged
            self.cache[word] = parts
        return self.cache[word]

    def tokenize(self, text):
        return [t for piece in _PRETOKENIZE.findall(text)
                for t in self._bpe("".join(self.byte_map[b] for b in piece.encode("utf-8")))]

    def encode(self, text, max_len=50):
        ids = [self.vocab.get(tok, self.unk) for tok in self.tokenize(text)]
        return [self.bos] + ids[:max_len - 2] + [self.eos]          # truncation keeps <s> ... </s>

    def encode_batch(self, texts, max_len=50):
        return pad_batch([self.encode(t, max_len) for t in texts], max_len, self.pad)


# Built-in vocabulary of the tiny presets: the four instructions of thesis Table 1 plus the colour words of §7.1
# (orange/blue/black are trained colours, red/yellow the unseen ones). Ids 0-3 are BART's specials; the list order
# is part of every tiny checkpoint, so only append.
TINY_WORDS = ("pick up orange cube and place inside white box the cloth by a visible corner drop into "
              "of fold it over to opposite side blue black red yellow green left right").split()


class WordTokenizer:
    """Lower-cased words -> ids (unknown words -> <unk> 3), <s> ... </s>, right-padded with <pad> 1."""

    def __init__(self, words=TINY_WORDS):
        self.vocab = {w: i for i, w in enumerate(dict.fromkeys(["<s>", "<pad>", "</s>", "<unk>", *words]))}
        self.bos, self.pad, self.eos, self.unk = 0, 1, 2, 3

    def __len__(self):
        return len(self.vocab)

    def tokenize(self, text):
        return re.findall(r"[a-z0-9]+", text.lower())

    encode, encode_batch = BartTokenizer.encode, BartTokenizer.encode_batch   # the same <s> ... </s> framing, padding
