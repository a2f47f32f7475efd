"""Language encoders: Flax BERT (real all-MiniLM-L6-v2 weights) and Flax T5 (tiny random checkpoints)
against the transformers PyTorch models, the prompt tokenizer, and trainable-layer selection."""
import json
import os

os.environ["HF_HUB_OFFLINE"] = "1"

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402
import pytest  # noqa: E402

from models import language as lang  # noqa: E402
from models.lm_export import export_minilm  # noqa: E402
from models.t5 import relative_position_buckets  # noqa: E402

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

TOL = 1e-4
SENTENCES = [
    "Put the red block into the green bowl.",
    "Stack the objects in this order.",
    "Rotate the polka dot heart 120 degrees.",
    "Sweep all the small objects into the zone without exceeding the line.",
    "This is a dax. Put a dax into a blicket.",
    "Follow this motion.",
    "Rearrange to this scene, then restore it.",
    "Twist all rainbow objects.",
    "Move the ring onto the hanoi stand, keeping the order of the stack.",
    "Pick.",
]


def _pad(rows, pad_id):
    """rows: list of int lists -> ids [B, L] int32, mask [B, L] bool (right padding)."""
    length = max(map(len, rows))
    ids = np.full((len(rows), length), pad_id, np.int32)
    mask = np.zeros((len(rows), length), bool)
    for i, r in enumerate(rows):
        ids[i, :len(r)], mask[i, :len(r)] = r, True
    return ids, mask


@pytest.fixture(scope="module")
def minilm():
    module, params, tok = lang.load_language_model("minilm")
    encode = jax.jit(lambda p, x, m: module.apply({"params": p}, x, m, True, method="encode"))
    embed = jax.jit(lambda p, i: module.apply({"params": p}, i, method="embed"))
    return module, params, tok, encode, embed


@pytest.fixture(scope="module")
def torch_bert():
    model = transformers.BertModel.from_pretrained(str(lang.minilm_path()), local_files_only=True)
    return model.eval()


@pytest.fixture(scope="module")
def batch(minilm):
    tok = minilm[2]
    return _pad([tok.tokenize_prompt(s) for s in SENTENCES], tok.pad_id)


def _torch_out(model, mask, **inputs):
    with torch.no_grad():
        inputs = {k: torch.from_numpy(np.asarray(v)) for k, v in inputs.items()}
        out = model(**inputs, attention_mask=torch.from_numpy(mask.astype(np.int64)))
    return out.last_hidden_state.numpy()


def test_minilm_matches_torch_bert(minilm, torch_bert, batch):
    module, params, _, encode, embed = minilm
    ids, mask = batch
    assert module.width == 384 and ids.shape[0] == 10 and not mask.all()  # the batch has padding
    ours = np.asarray(module.apply({"params": params}, jnp.asarray(ids), jnp.asarray(mask)))
    ref = _torch_out(torch_bert, mask, input_ids=ids.astype(np.int64))
    assert ours.shape == ref.shape == (*ids.shape, 384)
    err = np.abs(ours - ref)[mask].max()
    assert err < TOL, err
    # The embeddings path (embed -> encode) gives the same numbers as the ids path.
    via_embeds = np.asarray(encode(params, embed(params, jnp.asarray(ids)), jnp.asarray(mask)))
    assert np.abs(via_embeds - ours)[mask].max() < 1e-5  # jit vs eager rounding only


def test_minilm_inputs_embeds_matches_torch(minilm, torch_bert, batch):
    """Arbitrary (non-table) embeddings: positions, token types and LayerNorm are added as in HF."""
    _, params, _, encode, _ = minilm
    _, mask = batch
    x = np.random.default_rng(0).normal(0, 0.05, (*mask.shape, 384)).astype(np.float32)
    ours = np.asarray(encode(params, jnp.asarray(x), jnp.asarray(mask)))
    ref = _torch_out(torch_bert, mask, inputs_embeds=x)
    assert np.abs(ours - ref)[mask].max() < TOL


def test_embed_is_checkpoint_table(minilm):
    from safetensors.numpy import load_file

    _, params, tok, _, embed = minilm
    table = load_file(str(lang.minilm_path() / "model.safetensors"))["embeddings.word_embeddings.weight"]
    ids = np.array([tok.tokenize_prompt("put the block")], np.int32)
    np.testing.assert_array_equal(np.asarray(embed(params, jnp.asarray(ids)))[0], table[ids[0]])


def test_padding_does_not_change_real_tokens(minilm, batch):
    _, params, _, encode, embed = minilm
    ids, mask = batch
    x = np.asarray(embed(params, jnp.asarray(ids)))
    extra = 7
    rng = np.random.default_rng(1)
    padded = np.concatenate([x, rng.normal(0, 1, (x.shape[0], extra, 384)).astype(np.float32)], 1)
    pmask = np.concatenate([mask, np.zeros((mask.shape[0], extra), bool)], 1)
    garbage = np.where(pmask[..., None], padded, rng.normal(0, 1, padded.shape).astype(np.float32))
    short = np.asarray(encode(params, jnp.asarray(x), jnp.asarray(mask)))
    long = np.asarray(encode(params, jnp.asarray(garbage), jnp.asarray(pmask)))
    assert np.abs(long[:, :x.shape[1]] - short)[mask].max() < 1e-5


def test_dropout_is_seeded_and_off_when_deterministic(minilm, batch):
    module, params, _, _, _ = minilm
    ids, mask = (jnp.asarray(a[:2]) for a in batch)
    fn = jax.jit(lambda p, k, det: module.apply(  # noqa: E731
        {"params": p}, ids, mask, det, rngs={"dropout": k}), static_argnums=2)
    run = lambda k, det: fn(params, k, det)  # noqa: E731
    det, a, b, c = (np.asarray(run(jax.random.key(k), d)) for k, d in ((0, True), (0, False), (0, False),
                                                                        (1, False)))
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - det).max() > 1e-2 and np.abs(a - c).max() > 1e-2
    np.testing.assert_array_equal(det, np.asarray(run(jax.random.key(1), True)))


def test_bf16_compute_is_close(minilm, batch):
    module, params, _, _, _ = minilm
    ids, mask = (jnp.asarray(a[:2]) for a in batch)
    half, _, _ = lang.load_language_model("minilm", dtype=jnp.bfloat16)
    lo = jax.jit(lambda p: half.apply({"params": p}, ids, mask))(params)
    hi = jax.jit(lambda p: module.apply({"params": p}, ids, mask))(params)
    assert lo.dtype == jnp.bfloat16 and hi.dtype == jnp.float32
    err = float(jnp.abs(lo.astype(jnp.float32) - hi)[mask].max())
    assert 0 < err < 0.1, err  # unit-scale outputs after the final LayerNorm


# ------------------------------------------------------------------------------------------ T5

def _write_tiny_tokenizer(path, vocab_size):
    from tokenizers import Tokenizer, models, pre_tokenizers

    words = ["put", "the", "into", "red", "block", "bowl", "."]
    vocab = {"<pad>": 0, "</s>": 1, "<unk>": 2, **{w: i + 3 for i, w in enumerate(words)}}
    assert len(vocab) <= vocab_size
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.WhitespaceSplit()
    tok.save(str(path / "tokenizer.json"))


@pytest.fixture(scope="module", params=["relu", "gated-gelu"])
def tiny_t5(request, tmp_path_factory):
    cfg = transformers.T5Config(vocab_size=64, d_model=32, d_kv=8, d_ff=64, num_layers=3, num_heads=4,
                                dropout_rate=0.1, feed_forward_proj=request.param)
    torch.manual_seed(0)
    model = transformers.T5EncoderModel(cfg).eval()
    with torch.no_grad():  # HF zero-ish init leaves norms at 1; perturb so they are tested too
        for n, p in model.named_parameters():
            if "layer_norm" in n:
                p.add_(0.3 * torch.randn_like(p))
    path = tmp_path_factory.mktemp(f"t5_{request.param}")
    model.save_pretrained(str(path), safe_serialization=True)
    assert not (path / "pytorch_model.bin").exists()
    _write_tiny_tokenizer(path, cfg.vocab_size)
    module, params, tok = lang.load_language_model("t5", path)
    return model, module, params, tok


def test_tiny_t5_matches_torch(tiny_t5):
    model, module, params, _ = tiny_t5
    rng = np.random.default_rng(2)
    lengths = [40, 33, 7]  # 40 > 8 exercises the logarithmic buckets
    mask = np.arange(40)[None] < np.array(lengths)[:, None]
    x = rng.normal(0, 1, (3, 40, 32)).astype(np.float32)
    ours = module.apply({"params": params}, jnp.asarray(x), jnp.asarray(mask), True, method="encode")
    ours = np.asarray(ours)
    ref = _torch_out(model, mask, inputs_embeds=x)
    assert module.width == 32
    assert np.abs(ours - ref)[mask].max() < TOL
    ids = rng.integers(0, 64, (2, 9))
    ours_ids = np.asarray(module.apply({"params": params}, jnp.asarray(ids), jnp.ones((2, 9), bool)))
    np.testing.assert_allclose(ours_ids, _torch_out(model, np.ones((2, 9), bool), input_ids=ids), atol=TOL)


def test_t5_buckets_match_hf():
    ref = transformers.models.t5.modeling_t5.T5Attention._relative_position_bucket
    length = 300
    rel = torch.arange(length)[None, :] - torch.arange(length)[:, None]
    np.testing.assert_array_equal(relative_position_buckets(length, 32, 128), ref(rel, True, 32, 128).numpy())


def test_t5_tokenizer_end_token(tiny_t5):
    tok = tiny_t5[3]
    items = tok.tokenize_prompt("put the {dragged_obj} into the {base_obj} .", ["dragged_obj", "base_obj"])
    assert items == [3, 4, "dragged_obj", 5, 4, "base_obj", 9, 1]  # </s> (id 1) at the end, no BOS
    assert tok.end_token == "</s>" and tok.begin_id is None and tok.pad_id == 0


def test_t5_refuses_pickle_checkpoints(tmp_path):
    (tmp_path / "config.json").write_text(json.dumps({"d_model": 32}))
    (tmp_path / "pytorch_model.bin").write_bytes(b"not read")
    (tmp_path / "tokenizer.json").write_text("{}")
    with pytest.raises(FileNotFoundError, match="safetensors"):
        lang.load_language_model("t5", tmp_path)


# ------------------------------------------------------------------------------------------ API

def test_factory_rejects_bad_names():
    with pytest.raises(ValueError, match="minilm.*t5"):
        lang.load_language_model("gpt2")
    with pytest.raises(ValueError, match="path"):
        lang.load_language_model("t5")


def test_placeholders_stay_single_items(minilm):
    tok = minilm[2]
    assert len(lang.PLACEHOLDER_NAMES) == 42
    text = "Put the {dragged_obj_1} into the {base_obj}."
    items = tok.tokenize_prompt(text, ["dragged_obj_1", "base_obj"])
    assert items[0] == tok.begin_id == 101 and items[-1] == tok.end_id == 102  # [CLS] ... [SEP]
    assert [x for x in items if isinstance(x, str)] == ["dragged_obj_1", "base_obj"]
    words = [x for x in items if isinstance(x, int)]
    plain = tok.tokenize_prompt("Put the into the.")
    assert words == plain  # the text pieces are the pretrained word pieces, in order
    every = " ".join("{" + n + "}" for n in reversed(lang.PLACEHOLDER_NAMES))
    assert tok.tokenize_prompt(every)[1:-1] == list(reversed(lang.PLACEHOLDER_NAMES))
    assert tok.tokenize_prompt("see {frame_0}{frame_1}, then {scene}.")[2:4] == ["frame_0", "frame_1"]


def test_placeholder_errors_and_extra_names(minilm):
    tok = minilm[2]
    with pytest.raises(ValueError, match="unknown placeholders"):
        tok.tokenize_prompt("Put the {nope} there.")
    with pytest.raises(ValueError, match="not in the given names"):
        tok.tokenize_prompt("Put {dragged_obj} into {base_obj}.", ["dragged_obj"])
    with pytest.raises(ValueError, match="separate words"):
        tok.tokenize_prompt("Put {dragged_obj}s away.")
    items = tok.tokenize_prompt("into {base_obj_2} then {base_obj_3}.", ["base_obj_2", "base_obj_3"])
    assert [x for x in items if isinstance(x, str)] == ["base_obj_2", "base_obj_3"]


def _leaves_by_label(labels):
    flat = jax.tree_util.tree_flatten_with_path(labels)[0]
    return {jax.tree_util.keystr(k): v for k, v in flat}


def test_trainable_mask_is_last_two_layers(minilm, tiny_t5):
    params = minilm[1]
    mask = _leaves_by_label(lang.trainable_mask(params))
    trained = {k for k, v in mask.items() if v}
    assert trained and all(k.startswith(("['layer_4']", "['layer_5']")) for k in trained)
    n_layer = len(jax.tree.leaves(params["layer_5"]))
    assert len(trained) == 2 * n_layer and len(mask) == len(jax.tree.leaves(params))
    t5_params = tiny_t5[2]
    labels = lang.trainable_labels(t5_params)
    assert set(jax.tree.leaves(labels["block_1"])) == {"lm_layer_1"}
    assert set(jax.tree.leaves(labels["block_2"])) == {"lm_layer_2"}
    for k in ("shared", "relative_attention_bias", "block_0", "final_layer_norm"):
        assert set(jax.tree.leaves(labels[k])) == {"frozen"}, k
    assert jax.tree.leaves(lang.trainable_labels(t5_params, train_final_norm=True)["final_layer_norm"]) == [
        "lm_final_norm"]
    with pytest.raises(ValueError):
        lang.trainable_labels(params, n_trainable=7)


def test_layerwise_lr_decay_in_optimizer(minilm, batch):
    module, params, _, _, _ = minilm
    ids, mask = (jnp.asarray(a[:2]) for a in batch)
    assert lang.layer_lr_scales(12, decay=0.5) == {"lm_layer_10": 0.25, "lm_layer_11": 0.5}
    lr = 1e-3
    tx = lang.language_optimizer(params, lr, decay=0.65)
    loss = lambda p: jnp.mean(module.apply({"params": p}, ids, mask) ** 2)  # noqa: E731
    grads = jax.jit(jax.grad(loss))(params)
    updates, _ = tx.update(grads, tx.init(params), params)
    step = {k: max(float(jnp.abs(u).max()) for u in jax.tree.leaves(v)) for k, v in updates.items()}
    # First Adam step moves each parameter by ~lr*scale (|g| >> eps), frozen ones not at all.
    assert step["layer_5"] == pytest.approx(0.65 * lr, rel=1e-3)
    assert step["layer_4"] == pytest.approx(0.65 ** 2 * lr, rel=1e-3)
    assert all(step[k] == 0.0 for k in ("embeddings", "layer_0", "layer_3"))


def test_export_float16_copy_loads_close_to_the_package(minilm, batch, tmp_path):
    """export_minilm writes a half-size copy for hosts without the package; it loads through the
    same loader and encodes within float16 rounding of the float32 weights."""
    sizes = export_minilm(tmp_path / "m", "float16")
    assert set(sizes) == {"config.json", "tokenizer.json", "model.safetensors"}
    assert sizes["model.safetensors"] < 0.55 * (lang.minilm_path() / "model.safetensors").stat().st_size
    module, params, tok, _, _ = minilm
    module16, params16, tok16 = lang.load_language_model("minilm", tmp_path / "m")
    assert jax.tree.map(jnp.shape, params16) == jax.tree.map(jnp.shape, params)
    assert params16["layer_0"]["output_dense"]["kernel"].dtype == jnp.float32
    ids, mask = batch
    out = module.apply({"params": params}, ids, mask)
    out16 = module16.apply({"params": params16}, ids, mask)
    assert 0 < float(jnp.abs(out - out16).max()) < 2e-2
    assert tok16.tokenize_prompt("Put the {dragged_obj} into the {base_obj}.") == \
            tok.tokenize_prompt("Put the {dragged_obj} into the {base_obj}.")
    export_minilm(tmp_path / "m", "none")
    assert not (tmp_path / "m" / "model.safetensors").exists()
    with pytest.raises(FileNotFoundError, match="model.safetensors"):
        lang.load_language_model("minilm", tmp_path / "m")
    with pytest.raises(ValueError, match="float16"):
        export_minilm(tmp_path / "x", "int4")


def test_random_init_module_has_the_checkpoint_tree(minilm, batch, tmp_path):
    """language_model_module: the architecture from config.json alone (random weights)."""
    export_minilm(tmp_path / "m", "none")
    module, params, _, _, _ = minilm
    rand = lang.language_model_module("minilm", tmp_path / "m", jnp.bfloat16)
    ids, mask = batch
    p = rand.init(jax.random.key(0), ids, mask)["params"]
    assert jax.tree.map(jnp.shape, p) == jax.tree.map(jnp.shape, params)
    assert rand.apply({"params": p}, ids, mask).dtype == jnp.bfloat16
    with pytest.raises(ValueError, match="unknown language model"):
        lang.language_model_module("gpt2")
