"""The tiny training config shared by the training tests (CPU stand-ins for the big encoders:
`lm.tiny`, a 1-layer 32-wide crop ViT and bbox MLP; everything else is the real small config)."""
from train.configs import base, small

TINY_VALUES = {
    "lm.tiny": True, "model.vit_width": 32, "model.vit_layers": 1, "model.vit_heads": 2,
    "model.vit_output_dim": 32, "model.bbox_hidden": 32, "model.dtype": "float32",
    "model.max_prompt_len": 128, "max_prompt_items": 48, "t_buckets": (4,), "batch_size": 4,
    "num_workers": 0, "num_threads": 2, "prefetch": 2, "progress": False, "lr": 1e-3,
    "eval_every": 10_000, "checkpoint_every": 10_000}


def tiny_config(dataset, **kw):
  """small.get_config() with TINY_VALUES, `dataset`, then the overrides `kw`."""
  return base.override(small.get_config(), {**TINY_VALUES, "dataset": dataset, **kw})
