"""The VIMA agent and its baselines in Flax (spec vima-policy.md §3-§10).

Public API: configs (`get_config`, sizes tables), the batch format (`Batch`, `Prompt`, `Images`,
`make_prompt_layout`), models (`make_model`, `MODELS`, `VIMAPolicy`, ...), the loss (`loss_fn`)
and action conversions (`models.action`). The language models live in `models.language`
(`load_language_model`). Object crops come from `vimajax.data.objects` (`encoder_inputs` converts
its views to the encoder's layout).
"""
from models import action
from models.baselines import (MODELS, FlamingoPolicy, GatoPolicy, GPTDecoderPolicy, GPTPolicy,
                              ObjectPerceiverPolicy, make_model, prompt_tokens_per_image)
from models.controller import GPTStack, XAttnGPT
from models.obj_encoder import ObjectEncoder, encoder_inputs
from models.sizes import (ALL_MODELS, ALL_SIZES, SATTN_SIZES, XATTN_SIZES, ModelConfig,
                          get_config)
from models.vima import (Batch, Images, Prompt, VIMAPolicy, check_prompt_fits, loss_fn,
                         make_prompt_layout)
