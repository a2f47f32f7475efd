"""Flax (linen) T5 encoder and a torch-free loader for local Hugging-Face T5 folders.

VIMA's prompt encoder is the pretrained t5-base encoder fed with `inputs_embeds` (vima-policy §4.1).
Structure (standard T5 v1.0 / v1.1 encoder):

* input dropout on `inputs_embeds` (T5 does not rescale embeddings);
* N pre-norm blocks: x += Drop(SelfAttn(RMSNorm(x))); x += Drop(FF(RMSNorm(x)));
* attention without 1/sqrt(d) scaling and without biases; a relative position bias (bidirectional
  buckets) computed once from block 0's table and shared by all blocks; padded keys get float32 min;
* FF: ReLU (`feed_forward_proj="relu"`) or gated (`"gated-gelu"`: gelu_tanh(wi_0 x) * wi_1 x);
* final RMS norm (no bias, no centring, eps from config, 1e-6 for t5) and dropout.

Methods: `embed(ids) -> [B, L, D]` (the `shared` table), `encode(inputs_embeds, mask, deterministic)`.
Parameter names: `shared`, `relative_attention_bias` (block 0's table in the checkpoint, stored at
the top level here because every block uses it), `block_{i}/...`, `final_layer_norm`.
"""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from models.bert import padding_bias, read_safetensors

# Hugging Face names; "gated-gelu" means the tanh approximation ("gelu_new") there as well.
_ACTIVATIONS = {
    "relu": jax.nn.relu,
    "gelu": lambda x: jax.nn.gelu(x, approximate=False),
    "gelu_new": lambda x: jax.nn.gelu(x, approximate=True),
    "silu": jax.nn.silu,
}
FEED_FORWARD_PROJ = ("relu", "gelu", "gelu_new", "silu", "gated-relu", "gated-gelu", "gated-gelu_new",
                     "gated-silu")


@dataclasses.dataclass(frozen=True)
class T5Config:
    """Encoder hyper-parameters (field names and defaults follow Hugging Face T5Config)."""

    vocab_size: int = 32128
    d_model: int = 768
    d_kv: int = 64
    d_ff: int = 3072
    num_layers: int = 12
    num_heads: int = 12
    relative_attention_num_buckets: int = 32
    relative_attention_max_distance: int = 128
    dropout_rate: float = 0.1
    layer_norm_epsilon: float = 1e-6
    feed_forward_proj: str = "relu"
    dtype: Any = jnp.float32  # computation dtype (not from config.json); params stay float32

    def __post_init__(self):
        if self.feed_forward_proj not in FEED_FORWARD_PROJ:
            raise ValueError(f"feed_forward_proj {self.feed_forward_proj!r} not supported; "
                             f"valid: {list(FEED_FORWARD_PROJ)}")

    @property
    def is_gated(self) -> bool:
        return self.feed_forward_proj.startswith("gated-")

    @property
    def activation(self) -> str:
        act = self.feed_forward_proj.removeprefix("gated-")
        return "gelu_new" if self.feed_forward_proj == "gated-gelu" else act

    @classmethod
    def from_json(cls, path: str | Path, **overrides) -> "T5Config":
        """Reads a Hugging-Face `config.json` (unknown keys are ignored); `overrides` win."""
        raw = json.loads(Path(path).read_text())
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in raw.items() if k in names and k != "dtype"}, **overrides)


def relative_position_buckets(length: int, num_buckets: int, max_distance: int) -> np.ndarray:
    """Bidirectional T5 buckets [L, L] int32 for relative position r = key - query (static numpy)."""
    rel = np.arange(length)[None, :] - np.arange(length)[:, None]
    half = num_buckets // 2
    buckets = (rel > 0).astype(np.int64) * half
    a = np.abs(rel)
    max_exact = half // 2
    with np.errstate(divide="ignore"):  # log(0) on the small branch, discarded by the where
        large = max_exact + (np.log(a.astype(np.float32) / max_exact) / math.log(max_distance / max_exact)
                             * (half - max_exact)).astype(np.float32)
    large = np.minimum(np.where(a < max_exact, 0, large).astype(np.int64), half - 1)
    return (buckets + np.where(a < max_exact, a, large)).astype(np.int32)


class RMSNorm(nn.Module):
    """T5 LayerNorm: x * rsqrt(mean(x^2) + eps) * scale (no bias, no centring; stats in float32)."""

    eps: float
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        scale = self.param("weight", nn.initializers.ones, (x.shape[-1],))
        x = x.astype(jnp.float32)
        var = jnp.mean(jnp.square(x), axis=-1, keepdims=True)
        return (scale * (x * jax.lax.rsqrt(var + self.eps))).astype(self.dtype)


class T5SelfAttention(nn.Module):
    config: T5Config

    @nn.compact
    def __call__(self, x: jax.Array, bias: jax.Array, deterministic: bool) -> jax.Array:
        """x [B, L, D], bias [B|1, H, L, L] (positions + padding) -> [B, L, D]."""
        cfg = self.config
        inner = cfg.num_heads * cfg.d_kv
        dense = lambda n, name: nn.Dense(n, use_bias=False, dtype=cfg.dtype, name=name)  # noqa: E731
        split = lambda t: t.reshape(*t.shape[:-1], cfg.num_heads, cfg.d_kv)  # noqa: E731
        q, k, v = (split(dense(inner, n)(x)) for n in ("q", "k", "v"))
        # No 1/sqrt(d): T5 folds the scale into the weights.
        logits = jnp.einsum("bqhd,bkhd->bhqk", q, k, preferred_element_type=jnp.float32) + bias
        weights = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
        weights = nn.Dropout(cfg.dropout_rate)(weights, deterministic=deterministic)
        out = jnp.einsum("bhqk,bkhd->bqhd", weights, v).reshape(*x.shape[:-1], inner)
        return dense(cfg.d_model, "o")(out)


class T5FeedForward(nn.Module):
    config: T5Config

    @nn.compact
    def __call__(self, x: jax.Array, deterministic: bool) -> jax.Array:
        cfg = self.config
        act = _ACTIVATIONS[cfg.activation]
        if cfg.is_gated:
            h = act(nn.Dense(cfg.d_ff, use_bias=False, dtype=cfg.dtype, name="wi_0")(x)) * nn.Dense(
                cfg.d_ff, use_bias=False, dtype=cfg.dtype, name="wi_1")(x)
        else:
            h = act(nn.Dense(cfg.d_ff, use_bias=False, dtype=cfg.dtype, name="wi")(x))
        h = nn.Dropout(cfg.dropout_rate)(h, deterministic=deterministic)
        return nn.Dense(cfg.d_model, use_bias=False, dtype=cfg.dtype, name="wo")(h)


class T5Block(nn.Module):
    config: T5Config

    @nn.compact
    def __call__(self, x: jax.Array, bias: jax.Array, deterministic: bool) -> jax.Array:
        cfg = self.config
        drop = nn.Dropout(cfg.dropout_rate)
        norm = lambda name: RMSNorm(cfg.layer_norm_epsilon, cfg.dtype, name=name)  # noqa: E731
        a = T5SelfAttention(cfg, name="SelfAttention")(norm("attn_norm")(x), bias, deterministic)
        x = x + drop(a, deterministic=deterministic)
        f = T5FeedForward(cfg, name="DenseReluDense")(norm("ff_norm")(x), deterministic)
        return x + drop(f, deterministic=deterministic)


class T5Encoder(nn.Module):
    """T5 encoder stack; `width` = d_model. See the module docstring."""

    config: T5Config

    @property
    def width(self) -> int:
        return self.config.d_model

    @property
    def num_layers(self) -> int:
        return self.config.num_layers

    def setup(self):
        cfg = self.config
        self.shared = nn.Embed(cfg.vocab_size, cfg.d_model, dtype=cfg.dtype)
        # Block 0's table in the checkpoint; computed once per call and shared by all blocks.
        self.relative_attention_bias = nn.Embed(cfg.relative_attention_num_buckets, cfg.num_heads)
        self.blocks = [T5Block(cfg, name=f"block_{i}") for i in range(cfg.num_layers)]
        self.final_layer_norm = RMSNorm(cfg.layer_norm_epsilon, cfg.dtype)
        self.dropout = nn.Dropout(cfg.dropout_rate)

    def embed(self, input_ids: jax.Array) -> jax.Array:
        """input_ids [B, L] int -> [B, L, d_model] rows of the shared table (not rescaled)."""
        return self.shared(input_ids)

    def position_bias(self, length: int) -> jax.Array:
        """[1, H, L, L] relative position bias shared by all blocks."""
        cfg = self.config
        buckets = relative_position_buckets(length, cfg.relative_attention_num_buckets,
                                            cfg.relative_attention_max_distance)
        return jnp.transpose(self.relative_attention_bias(jnp.asarray(buckets)), (2, 0, 1))[None]

    def encode(self, inputs_embeds: jax.Array, mask: jax.Array, deterministic: bool = True) -> jax.Array:
        """inputs_embeds [B, L, d_model], mask [B, L] bool (True = real) -> [B, L, d_model].

        Dropout needs an rng named "dropout" when deterministic=False.
        """
        bias = self.position_bias(inputs_embeds.shape[1]).astype(jnp.float32)
        bias = bias + padding_bias(mask.astype(bool))
        x = self.dropout(inputs_embeds.astype(self.config.dtype), deterministic=deterministic)
        for block in self.blocks:
            x = block(x, bias, deterministic)
        return self.dropout(self.final_layer_norm(x), deterministic=deterministic)

    def __call__(self, input_ids: jax.Array, mask: jax.Array, deterministic: bool = True) -> jax.Array:
        return self.encode(self.embed(input_ids), mask, deterministic)


# ---------------------------------------------------------------------------------------------
# Checkpoint conversion (numpy only; safetensors only, no pickle).

def convert_t5_state(tensors: dict[str, np.ndarray], config: T5Config) -> dict:
    """Hugging-Face T5 (T5EncoderModel or T5ForConditionalGeneration) tensors -> `T5Encoder` params.

    Decoder and lm_head tensors are ignored. The embedding is `shared.weight` or, if absent,
    `encoder.embed_tokens.weight`.
    """
    t = {k: np.asarray(v, np.float32) for k, v in tensors.items()}
    emb = t.get("shared.weight", t.get("encoder.embed_tokens.weight"))
    if emb is None:
        raise KeyError("checkpoint has neither 'shared.weight' nor 'encoder.embed_tokens.weight'")
    kernel = lambda name: {"kernel": t[name].T}  # noqa: E731  torch Linear (out, in) -> (in, out)
    ff = ("wi_0", "wi_1", "wo") if config.is_gated else ("wi", "wo")
    params: dict = {
        "shared": {"embedding": emb},
        "relative_attention_bias": {
            "embedding": t["encoder.block.0.layer.0.SelfAttention.relative_attention_bias.weight"]},
        "final_layer_norm": {"weight": t["encoder.final_layer_norm.weight"]},
    }
    for i in range(config.num_layers):
        p = f"encoder.block.{i}.layer"
        params[f"block_{i}"] = {
            "attn_norm": {"weight": t[f"{p}.0.layer_norm.weight"]},
            "SelfAttention": {n: kernel(f"{p}.0.SelfAttention.{n}.weight") for n in "qkvo"},
            "ff_norm": {"weight": t[f"{p}.1.layer_norm.weight"]},
            "DenseReluDense": {n: kernel(f"{p}.1.DenseReluDense.{n}.weight") for n in ff},
        }
    if f"encoder.block.{config.num_layers}.layer.0.layer_norm.weight" in t:
        raise ValueError(f"checkpoint has more than config.num_layers={config.num_layers} encoder blocks")
    return params


def load_t5(model_dir: str | Path, dtype: Any = jnp.float32) -> tuple[T5Encoder, dict]:
    """Reads `config.json` + `model.safetensors` from a local Hugging-Face T5 folder -> (module, params).

    Only safetensors is supported: `pytorch_model.bin` is a pickle and is refused. `dtype` is the
    computation dtype (e.g. jnp.bfloat16 on GPU); params are float32.
    """
    model_dir = Path(model_dir)
    config = T5Config.from_json(model_dir / "config.json", dtype=dtype)
    params = convert_t5_state(read_safetensors(model_dir), config)
    return T5Encoder(config), jax.tree.map(jnp.asarray, params)
