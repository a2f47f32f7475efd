"""Evaluation: the four-level protocol (`eval.protocol`), result tables (`eval.tables`), the
paper's numbers (`eval.paper`) and the robustness variants (`eval.variants`)."""
