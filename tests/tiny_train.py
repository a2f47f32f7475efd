"""The tiny training config shared by the training tests (CPU stand-ins for the big encoders:
`lm.tiny`, a 1-layer 32-wide crop ViT and bbox MLP; everything else is the real small config).

Batch and padding are sized for the tests' synthetic datasets (8 episodes of <= 3 steps, prompts of
<= 20 items / 50 slots): batch 8, one t bucket of 3, 64 prompt slots, 32 prompt items. One shape set
for every test, so in one pytest process the eager parameter init (op by op on the CPU, about a
minute to compile its ops the first time) is compiled once."""
from train.configs import base, small

TINY_VALUES = {
    "lm.tiny": True, "model.vit_width": 32, "model.vit_layers": 1, "model.vit_heads": 2,
    "model.vit_output_dim": 32, "model.bbox_hidden": 32, "model.dtype": "float32",
    "model.max_prompt_len": 64, "max_prompt_items": 32, "t_buckets": (3,), "batch_size": 8,
    "num_workers": 0, "num_threads": 2, "prefetch": 2, "progress": False, "lr": 1e-3,
    "eval_every": 10_000, "checkpoint_every": 10_000}


def tiny_config(dataset, **kw):
  """small.get_config() with TINY_VALUES, `dataset`, then the overrides `kw`."""
  return base.override(small.get_config(), {**TINY_VALUES, "dataset": dataset, **kw})
