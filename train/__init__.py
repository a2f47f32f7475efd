"""Behaviour-cloning training of the VIMA agent and its baselines (spec vima-policy §9).

  python -m train.bc --config small            # thin main -> train_lib.train_and_evaluate
  from train.train_lib import train_and_evaluate, train_step, eval_step

Modules: `configs/` (configs as code, one file per size / baseline), `input_pipeline` (grain
loader, bucketing, object augmentation), `optim` (AdamW + schedule + LM freezing / LLRD),
`checkpoints` (orbax latest + best), `metrics_writer` (CSV, TensorBoard, PNG), `train_lib`.
See docs/training.md.
"""
