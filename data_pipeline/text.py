"""Instruction embeddings: pluggable encoders and a content-hash cache (docs/design.md "Text embeddings").

An encoder has `name`, `dim` and `encode(texts: list[str]) -> list[np.ndarray [L_i, dim]]`
(each at its true token length; Wan zero-pads to text_len, the loader does that).

- `UMT5TextEncoder`: `transformers.UMT5EncoderModel` (umT5-XXL for the real model). Built
  from a local checkpoint directory (`from_pretrained(path)`, tokenizer from the same
  directory) or, in tests, from a tiny `UMT5Config` with random weights and the byte-level
  tokenizer below; nothing is ever downloaded.
- `HashTextEncoder`: deterministic and cheap (for tiny configs): each whitespace token gets a
  unit vector seeded by the SHA-256 of the token, plus a fixed sinusoidal position term.

`TextCache(encoder)` embeds each distinct instruction once; the key is
`text_id(encoder.name, text)` (SHA-256 of both, 16 hex digits), so a shard set never mixes
embeddings of two encoders under one id.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from tau0_jax.base.schema import Episode


def text_id(encoder_name: str, text: str) -> str:
    return hashlib.sha256(f"{encoder_name}\x00{text}".encode()).hexdigest()[:16]


class HashTextEncoder:
    """Deterministic token-hash embeddings [n_tokens, dim] (at least one token per text)."""

    def __init__(self, dim: int = 24, max_len: int = 64):
        self.dim, self.max_len = dim, max_len
        self.name = f"hash_d{dim}"

    def _token(self, token: str) -> np.ndarray:
        seed = int.from_bytes(hashlib.sha256(token.encode()).digest()[:8], "little")
        v = np.random.default_rng(seed).standard_normal(self.dim)
        return v / np.linalg.norm(v)

    def encode(self, texts: list[str]) -> list[np.ndarray]:
        out = []
        freqs = 1.0 / (100.0 ** (np.arange(self.dim // 2) / max(self.dim // 2, 1)))
        for t in texts:
            tokens = t.lower().split()[: self.max_len] or [""]
            pos = np.arange(len(tokens))[:, None] * freqs[None]
            pe = np.zeros((len(tokens), self.dim))
            pe[:, 0 : 2 * (self.dim // 2) : 2], pe[:, 1 : 2 * (self.dim // 2) : 2] = np.sin(pos), np.cos(pos)
            out.append((np.stack([self._token(w) for w in tokens]) + 0.1 * pe).astype(np.float32))
        return out


class ByteTokenizer:
    """ByT5-style ids: UTF-8 byte + 3 (0 pad, 1 eos, 2 unk), then eos; ids mod vocab size."""

    def __init__(self, vocab_size: int, max_len: int = 512):
        self.vocab_size, self.max_len = vocab_size, max_len

    def __call__(self, text: str) -> list[int]:
        ids = [(b + 3) % self.vocab_size for b in text.encode()][: self.max_len - 1]
        return ids + [1]


class UMT5TextEncoder:
    """umT5 encoder last hidden states at true length, float32, on CPU (torch)."""

    def __init__(self, model, tokenizer=None, name: str = "umt5", max_len: int = 512):
        self.model = model.eval()
        self.dim = int(model.config.d_model)
        self.max_len = max_len
        self.tokenizer = tokenizer if tokenizer is not None else ByteTokenizer(model.config.vocab_size, max_len)
        self.name = name

    @classmethod
    def from_pretrained(cls, path: str, max_len: int = 512) -> UMT5TextEncoder:
        """A local directory holding a UMT5EncoderModel checkpoint and its tokenizer. Only local
        directories are read: anything else (e.g. a hub id like "google/umt5-xxl") fails at
        once, before transformers could try the network."""
        if not os.path.isdir(path):
            raise FileNotFoundError(
                f"umT5 text encoder {path!r} is not a local directory: only local checkpoint directories are read "
                "(download the model first, then pass its directory as --text-encoder umt5:<dir>)"
            )
        # transformers (the `data` extra) loads only when a umT5 encoder is used
        from transformers import AutoTokenizer, UMT5EncoderModel

        tok = AutoTokenizer.from_pretrained(path, local_files_only=True)
        model = UMT5EncoderModel.from_pretrained(path, local_files_only=True)

        def tokenize(text):
            return tok(text, truncation=True, max_length=max_len)["input_ids"]

        return cls(model, tokenize, name=f"umt5:{path.rstrip('/').split('/')[-1]}", max_len=max_len)

    @classmethod
    def tiny_random(cls, d_model: int = 24, seed: int = 0) -> UMT5TextEncoder:
        """A 2-layer UMT5 encoder with random weights from a local config (tests)."""
        # torch and transformers (the `data` extra) load only when a umT5 encoder is used
        import torch
        from transformers import UMT5Config, UMT5EncoderModel

        torch.manual_seed(seed)
        cfg = UMT5Config(
            vocab_size=512,
            d_model=d_model,
            d_kv=8,
            d_ff=48,
            num_layers=2,
            num_heads=2,
            relative_attention_num_buckets=8,
            relative_attention_max_distance=32,
        )
        return cls(UMT5EncoderModel(cfg), name=f"umt5_tiny_d{d_model}_s{seed}")

    def encode(self, texts: list[str]) -> list[np.ndarray]:
        import torch  # the `data` extra, as in the constructors

        out = []
        with torch.no_grad():
            for t in texts:  # one at a time: true lengths, no padding to strip
                ids = torch.tensor([self.tokenizer(t)], dtype=torch.long)
                h = self.model(input_ids=ids, attention_mask=torch.ones_like(ids)).last_hidden_state[0]
                out.append(h.float().numpy())
        return out


class TextCache:
    """Embeds each distinct instruction once, keyed by `text_id(encoder.name, text)`.

    With `cache_dir`, embeddings also persist as `<cache_dir>/<text_id>.npz` (text + embedding),
    so a resumed or parallel build never re-encodes an instruction another run encoded.
    """

    def __init__(self, encoder, cache_dir: str | Path | None = None):
        self.encoder = encoder
        self.cache_dir = Path(cache_dir) if cache_dir is not None else None
        self.table: dict[str, tuple[str, np.ndarray]] = {}
        self.calls = 0  # texts actually sent to the encoder

    def _load(self, i: str) -> bool:
        if self.cache_dir is None or not (self.cache_dir / f"{i}.npz").exists():
            return False
        with np.load(self.cache_dir / f"{i}.npz", allow_pickle=False) as z:
            self.table[i] = (str(z["text"]), z["embedding"].astype(np.float32))
        return True

    def get(self, texts: Iterable[str]) -> dict[str, tuple[str, np.ndarray]]:
        texts = list(dict.fromkeys(texts))
        ids = [text_id(self.encoder.name, t) for t in texts]
        todo = [(i, t) for i, t in zip(ids, texts, strict=True) if i not in self.table and not self._load(i)]
        if todo:
            embs = self.encoder.encode([t for _, t in todo])
            self.calls += len(todo)
            for (i, t), e in zip(todo, embs, strict=True):
                self.table[i] = (t, np.asarray(e, np.float32))
                if self.cache_dir is not None:
                    self.cache_dir.mkdir(parents=True, exist_ok=True)
                    tmp = self.cache_dir / f"{i}.tmp.npz"
                    np.savez(tmp, text=np.array(t), embedding=self.table[i][1])
                    os.replace(tmp, self.cache_dir / f"{i}.npz")
        return {i: self.table[i] for i in ids}

    def assign(self, episodes: Iterable[Episode]) -> dict[str, tuple[str, np.ndarray]]:
        """Set ep.text_id for episodes with an instruction; return their (text, embedding) table."""
        episodes = list(episodes)
        table = self.get(ep.instruction for ep in episodes if ep.instruction)
        for ep in episodes:
            ep.text_id = text_id(self.encoder.name, ep.instruction) if ep.instruction else ""
        return table
