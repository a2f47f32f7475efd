"""The dropout-PRNG A/B: `benchmarks.model --dropout`, `benchmarks.train --dropout` parsing, and
`config.prng_impl` in training (train_lib.prng_key / dropout_key, resume with an rbg key).

CPU, tiny widths: the model benchmark runs the 2M policy at batch 2 with the quick widths and the
tiny LM; the resume test is test_train's resume recipe with prng_impl="rbg"."""
import csv
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import linen as nn

from benchmarks import model as bm
from train import train_lib
from train.configs import base, small

pytestmark = pytest.mark.timeout(900)

TINY_ARGS = ["--sizes", "2M", "--batch", "2", "--steps", "2", "--objects", "2", "--prompt-words",
             "6", "--prompt-images", "1", "--prompt-objects", "2", "--prompt-len", "0", "--lm",
             "tiny", "--quick", "--iters", "2", "--warmup", "1"]


def rows_by_variant(path):
  with open(path) as f:
    rows = list(csv.DictReader(f))
  out = {}
  for r in rows:
    out.setdefault(json.loads(r["config"])["dropout"], []).append(r)
  return out


# ----------------------------------------------------------------------------- parsing, keys
def test_parse_dropout_and_errors():
  assert bm.parse_dropout("threefry, rbg,off") == ["threefry", "rbg", "off"]
  for bad in ("philox", "rbg,rbg", "", "threefry,fast"):
    with pytest.raises(ValueError, match="threefry.*rbg.*unsafe_rbg.*off"):
      bm.parse_dropout(bad)
  with pytest.raises(SystemExit):
    bm.main(["--sizes", "2M", "--dropout", "philox"])
  from benchmarks import train as bt
  with pytest.raises(SystemExit):
    bt.main(["--sizes", "2M", "--dropout", "rbg,bogus"])


def test_bench_keys_have_the_named_impl():
  impl = lambda v: str(jax.random.key_impl(bm.dropout_key(v)))
  assert "threefry" in impl("threefry") and "threefry" in impl("off")
  assert "rbg" in impl("rbg") and "unsafe" not in impl("rbg") and "unsafe_rbg" in impl("unsafe_rbg")


def test_random_bits_count_and_flops_do_not_depend_on_the_variant():
  drop = nn.Dropout(0.1)
  w = jnp.ones((8, 16))

  def loss(w, x, key, det):
    return jnp.sum(drop.apply({}, x @ w, deterministic=det, rngs={"dropout": key}) ** 2)

  x = jnp.ones((4, 8))
  jx = {v: jax.make_jaxpr(jax.grad(lambda w, x, k: loss(w, x, k, v == "off")))(
      w, x, bm.dropout_key(v)).jaxpr for v in bm.DROPOUT_VARIANTS}
  assert {v: bm.jaxpr_random_bits(j) for v, j in jx.items()} == {
      "threefry": 4 * 16, "rbg": 4 * 16, "unsafe_rbg": 4 * 16, "off": 0}
  assert len({bm.jaxpr_matmul_flops(j) for j in jx.values()}) == 1


def test_prng_impl_config_field_and_errors(tmp_path):
  c = small.get_config()
  assert c.prng_impl == "threefry"  # default: runs stay bit-identical to before the field
  with pytest.raises(ValueError, match=r"'philox'.*\['rbg', 'threefry', 'unsafe_rbg'\]"):
    train_lib.check_prng_impl("philox")
  bad = base.override(c, {"prng_impl": "philox", "dataset": str(tmp_path / "missing")})
  with pytest.raises(ValueError, match="prng_impl"):  # before the (missing) dataset is looked at
    train_lib.train_and_evaluate(bad, tmp_path / "wd", log=lambda *_: None)


def test_dropout_key_is_derived_from_seed_and_impl():
  c = small.get_config()
  old = jax.random.fold_in(jax.random.key(c.seed), 2)  # the key before prng_impl existed
  k = train_lib.dropout_key(c)
  assert str(jax.random.key_impl(k)) == str(jax.random.key_impl(old))
  np.testing.assert_array_equal(jax.random.key_data(k), jax.random.key_data(old))
  r1 = train_lib.dropout_key(base.override(c, {"prng_impl": "rbg"}))
  r2 = train_lib.dropout_key(base.override(c, {"prng_impl": "rbg"}))
  r3 = train_lib.dropout_key(base.override(c, {"prng_impl": "rbg", "seed": 1}))
  assert "rbg" in str(jax.random.key_impl(r1))
  np.testing.assert_array_equal(jax.random.key_data(r1), jax.random.key_data(r2))
  assert not np.array_equal(jax.random.key_data(r1), jax.random.key_data(r3))
  # the step fold train_step does gives the same masks twice and different ones per step
  bits = lambda k, s: np.asarray(jax.random.bits(jax.random.fold_in(k, s), (64,)))
  np.testing.assert_array_equal(bits(r1, 3), bits(r2, 3))
  assert not np.array_equal(bits(r1, 3), bits(r1, 4))


# ----------------------------------------------------------------------------- end to end
@pytest.mark.slow  # ~55 s on the 2-core CI; test_model_benchmark_budget_skips_later_variants runs variants too
def test_model_benchmark_variants_end_to_end(tmp_path, capsys):
  out = tmp_path / "rows.csv"
  bm.main(TINY_ARGS + ["--dropout", "rbg,off", "--results", str(out), "--profile",
                       str(tmp_path / "prof"), "--profile-steps", "1"])
  by = rows_by_variant(out)
  assert set(by) == {"rbg", "off"}
  for rows in by.values():
    assert {r["metric"] for r in rows} == {"samples_per_s", "step_time", "compile_time"}
  conf = {v: json.loads(rows[0]["config"]) for v, rows in by.items()}
  assert conf["rbg"]["matmul_flops_per_step"] == conf["off"]["matmul_flops_per_step"] > 0
  assert conf["rbg"]["random_bits_per_step"] > 0 and conf["off"]["random_bits_per_step"] == 0
  # benchmarks.summary keeps the variants apart (the config differs)
  from benchmarks import summary
  figures = summary.latest(summary.load(str(out)))
  assert len(figures) == 6 and all(n == 1 for _, n in figures)
  text = capsys.readouterr().out
  assert "2M dropout=rbg:" in text and "2M dropout=off:" in text and "ms, MFU" in text
  assert "step time vs dropout=rbg: off " in text
  assert text.count("no device streams") == 2  # --profile ran after each variant (CPU: no GPU)
  assert (tmp_path / "prof" / "2M-rbg").is_dir() and (tmp_path / "prof" / "2M-off").is_dir()


def test_model_benchmark_budget_skips_later_variants(tmp_path, capsys):
  out = tmp_path / "rows.csv"
  # 1 s is spent by the init: the first variant still runs (the size started), the second not
  bm.main(TINY_ARGS + ["--dropout", "off,rbg", "--max-seconds", "1", "--results", str(out)])
  assert set(rows_by_variant(out)) == {"off"}
  assert "2M dropout=rbg: skipped, --max-seconds 1 spent" in capsys.readouterr().out


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
  from vimajax.gen import generate
  root = tmp_path_factory.mktemp("bcdata") / "ds8"
  generate(root, tasks="visual_manipulation,rotate,novel_noun,scene_understanding",
           episodes_per_task=2, source="synthetic", progress=False, shard_size=8,
           log=lambda *_: None)
  return str(root)


@pytest.mark.slow  # three tiny runs with their inits and compiles: 105-218 s on the shared CPU
def test_resume_with_rbg_dropout_matches_uninterrupted(dataset, tmp_path):
  import tiny_train  # tests/tiny_train.py
  quiet = lambda *_: None
  c = tiny_train.tiny_config(dataset, val_dataset=dataset, num_train_steps=4, checkpoint_every=2,
                             eval_every=100, **{"model.dropout": 0.1, "prng_impl": "rbg"})
  full = train_lib.train_and_evaluate(c, tmp_path / "full", log=quiet)
  part = train_lib.train_and_evaluate(base.override(c, {"halt_after_steps": 2}), tmp_path / "cut",
                                      log=quiet)
  assert part["step"] == 2
  rest = train_lib.train_and_evaluate(c, tmp_path / "cut", log=quiet)
  assert rest["step"] == 4
  a, b = jax.tree.leaves(full["state"].params), jax.tree.leaves(rest["state"].params)
  worst = max(float(np.abs(np.asarray(x) - np.asarray(y)).max()) for x, y in zip(a, b))
  assert worst <= 1e-6, worst
  moved = max(float(np.abs(np.asarray(x) - np.asarray(y)).max())
              for x, y in zip(a, jax.tree.leaves(part["state"].params)))
  assert moved > 0  # the last two steps did change the parameters


# ----------------------------------------------------------------------------- kernel profile
def test_kernel_times_sum_device_streams_only(tmp_path):
  import gzip
  from benchmarks import kernel_profile as kp
  meta = lambda pid, name, tid=None: {"ph": "M", "pid": pid, "name": "thread_name" if tid else
                                      "process_name", "args": {"name": name},
                                      **({"tid": tid} if tid else {})}
  x = lambda pid, tid, name, dur: {"ph": "X", "pid": pid, "tid": tid, "name": name, "ts": 0,
                                   "dur": dur}
  events = [meta(1, "/host:CPU"), meta(1, "python", 10), meta(2, "/device:GPU:0"),
            meta(2, "Stream #13(Compute)", 20), meta(2, "XLA Ops", 21),
            x(2, 20, "sm90_xmma_gemm_bf16bf16_bf16f32_f32_tn_n_tilesize128x128x64", 600.0),
            x(2, 20, "loop_multiply_fusion_12", 300.0), x(2, 20, "loop_multiply_fusion_7", 100.0),
            x(2, 21, "fusion.12", 999.0),  # derived XLA-op line: not counted again
            x(1, 10, "host work", 5000.0)]
  path = tmp_path / "perfetto_trace.json.gz"
  with gzip.open(path, "wt") as f:
    json.dump({"traceEvents": events}, f)
  t = kp.kernel_times(str(path))
  assert t["streams"] == 1 and t["busy_us"] == 1000.0 and t["gemm_us"] == 600.0
  assert t["kernels"]["loop_multiply_fusion_N"] == [400.0, 2]
  text = kp.format_summary(t, steps=2)
  assert "device busy 0.5 ms/step" in text and "GEMM kernels 0.3 ms (60%)" in text
  assert "no device streams" in kp.format_summary({"streams": 0}, 1)
  # a trace whose device lines are not called "Stream ...": every non-derived device line counts
  renamed = [dict(e, args={"name": "Kernels"}) if e.get("args", {}).get("name", "").startswith(
      "Stream") else e for e in events]
  with gzip.open(path, "wt") as f:
    json.dump({"traceEvents": renamed}, f)
  t = kp.kernel_times(str(path))
  assert t["streams"] == 1 and t["busy_us"] == 1000.0
  assert t["lines"] == {"/device:GPU:0 Kernels": 1000.0, "/device:GPU:0 XLA Ops": 999.0}


def test_profile_steps_writes_a_trace_on_cpu(tmp_path):
  from benchmarks import kernel_profile as kp
  f = jax.jit(lambda x: jnp.tanh(x @ x))
  x = jnp.ones((64, 64))
  trace = kp.profile_steps(lambda: f(x), 2, str(tmp_path / "prof"))
  assert trace and trace.endswith("perfetto_trace.json.gz")
  assert kp.kernel_times(trace)["streams"] == 0  # a CPU host has no device streams
