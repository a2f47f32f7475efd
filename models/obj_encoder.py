"""Object tokens (spec §3.2-3.5): the object encoder, fed by the crops of `vimajax.data.objects`.

Crop extraction (§3.2-3.3: visibility, boxes, square padding, INTER_AREA resize to 32x32, visible
objects first) lives in one place, `vimajax.data.objects` (`object_view` in numpy for the data
writer and the host-side policy, `object_view_jax` jittable for device rollouts). Its views are HWC
uint8 with int16 boxes; `encoder_inputs` converts them to this module's layout (CHW uint8 crops,
int32 boxes, bool mask).

`ObjectEncoder` (§3.5): one CLIP-style crop ViT shared by both views, a bbox MLP and a fusion Linear
per view (no view embedding); output front tokens then top tokens.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import linen as nn

CROP = 32
IMAGE_HW = (128, 256)
BBOX_DIVISORS = (256.0, 128.0, 128.0, 256.0)  # x_c / W, y_c / H, h / H, w / W (§3.4)
PIXEL_MEAN = (0.3471, 0.3429, 0.3383)
PIXEL_STD = (0.3011, 0.2961, 0.2956)
VIEWS = ("front", "top")

# PyTorch-default-like Linear init (kaiming-uniform a=sqrt(5) -> U(+-1/sqrt(fan_in))).
torch_linear = nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")


def encoder_inputs(view: dict, xp=np):
  """A `vimajax.data.objects.object_view(s)(_jax)` dict -> (crops uint8 [..., N, 3, 32, 32],
  bbox int32 [..., N, 4], obj_mask bool [..., N]) as `ObjectEncoder` takes them (stack the two
  views, front then top, on axis -3 / -2 / -1). `xp`: numpy, or jax.numpy for traced views."""
  crop = view["crop"]
  if crop.shape[-3:] != (CROP, CROP, 3):
    raise ValueError(f"crops must be HWC [..., {CROP}, {CROP}, 3], got {crop.shape}")
  return (xp.moveaxis(crop, -1, -3).astype(xp.uint8), view["bbox"].astype(xp.int32),
          view["mask"].astype(bool))


# ----------------------------------------------------------------------------- modules
class MLP(nn.Module):
  """Linear-ReLU-...-Linear with orthogonal init (gain sqrt 2; last layer `last_gain`), biases 0."""

  hidden: int
  out: int
  depth: int = 2  # number of hidden layers
  last_gain: float = float(np.sqrt(2.0))
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x):
    for i in range(self.depth):
      x = nn.Dense(self.hidden, dtype=self.dtype, name=f"dense_{i}",
                   kernel_init=nn.initializers.orthogonal(np.sqrt(2.0)))(x)
      x = nn.relu(x)
    return nn.Dense(self.out, dtype=self.dtype, name=f"dense_{self.depth}",
                    kernel_init=nn.initializers.orthogonal(self.last_gain))(x)


def stacked_init(base):
  """Applies an initializer independently to every group slice of a [G, ...] kernel."""
  def init(key, shape, dtype=jnp.float32):
    keys = jax.random.split(key, shape[0])
    return jax.vmap(lambda k: base(k, shape[1:], dtype))(keys)
  return init


class StackedMLP(nn.Module):
  """G independent MLPs evaluated as batched matmuls: x [..., G, in] -> [..., G, out].

  Same parameters as G separate `MLP`s (kernels stacked as [G, in, out]); one einsum per layer
  instead of G small matmuls (much faster to compile and to run). depth=0 is a stacked Linear.
  """

  groups: int
  hidden: int
  out: int
  depth: int = 2
  last_gain: float = float(np.sqrt(2.0))
  last_init: object = None  # overrides the last layer's init (e.g. torch_linear)
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x):
    for i in range(self.depth + 1):
      last = i == self.depth
      n_out = self.out if last else self.hidden
      init = (self.last_init or nn.initializers.orthogonal(self.last_gain)) if last else \
          nn.initializers.orthogonal(np.sqrt(2.0))
      w = self.param(f"kernel_{i}", stacked_init(init), (self.groups, x.shape[-1], n_out))
      b = self.param(f"bias_{i}", nn.initializers.zeros, (self.groups, n_out))
      x = jnp.einsum("...gi,gio->...go", x.astype(self.dtype), w.astype(self.dtype)) + \
          b.astype(self.dtype)
      if not last:
        x = nn.relu(x)
    return x


class CLIPBlock(nn.Module):
  """Pre-LN residual block: x + MHA(LN(x)); x + MLP(LN(x)) with QuickGELU (§3.5)."""

  width: int
  heads: int
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x, first_only: bool = False):
    """x [N, L, W] -> [N, L, W]; first_only: only token 0's output [N, 1, W] (its query attends to
    all L keys; the other tokens' queries and MLP, which nothing reads, are not computed)."""
    h = nn.LayerNorm(1e-5, dtype=self.dtype, name="ln_1")(x)
    q = h[:, :1] if first_only else h
    h = nn.MultiHeadDotProductAttention(
        self.heads, dtype=self.dtype, name="attn", kernel_init=nn.initializers.xavier_uniform(),
        deterministic=True)(q, h)
    x = (x[:, :1] if first_only else x) + h
    h = nn.LayerNorm(1e-5, dtype=self.dtype, name="ln_2")(x)
    h = nn.Dense(4 * self.width, dtype=self.dtype, kernel_init=torch_linear, name="c_fc")(h)
    h = h * jax.nn.sigmoid(1.702 * h)
    return x + nn.Dense(self.width, dtype=self.dtype, kernel_init=torch_linear, name="c_proj")(h)


class ViT(nn.Module):
  """CLIP-style ViT. images float NHWC [N, H, W, 3] (already normalised).

  pool="cls": class token + positions (1 + P), output LN_post(cls) @ proj -> [N, out_dim].
  pool="patches": no class token, output LN_post(patches) @ proj -> [N, P, out_dim] (§10.2).
  """

  width: int = 768
  layers: int = 4
  heads: int = 24
  patch: int = 16
  out_dim: int = 768
  pool: str = "cls"
  dtype: jnp.dtype = jnp.float32
  cls_only_last: bool = True  # pool="cls": the last block computes the class token alone (same output)

  @nn.compact
  def __call__(self, images):
    if self.pool not in ("cls", "patches"):
      raise ValueError(f"unknown pool {self.pool!r}; choose from ['cls', 'patches']")
    n = images.shape[0]
    x = nn.Conv(self.width, (self.patch, self.patch), strides=self.patch, padding="VALID",
                use_bias=False, dtype=self.dtype, kernel_init=torch_linear, name="conv1")(images)
    x = x.reshape(n, -1, self.width)  # row-major patches
    scale = self.width ** -0.5
    if self.pool == "cls":
      cls = self.param("cls_token", nn.initializers.normal(scale), (self.width,))
      x = jnp.concatenate([jnp.broadcast_to(cls.astype(x.dtype), (n, 1, self.width)), x], 1)
    pos = self.param("pos_embed", nn.initializers.normal(scale), (x.shape[1], self.width))
    x = nn.LayerNorm(1e-5, dtype=self.dtype, name="ln_pre")(x + pos.astype(x.dtype))
    for i in range(self.layers):  # with cls pooling the last block computes the class token only
      last_cls = self.cls_only_last and self.pool == "cls" and i == self.layers - 1
      x = CLIPBlock(self.width, self.heads, self.dtype, name=f"blocks_{i}")(x, last_cls)
    if self.pool == "cls":
      x = x[:, 0]
    x = nn.LayerNorm(1e-5, dtype=self.dtype, name="ln_post")(x)
    proj = self.param("projection", nn.initializers.normal(scale), (self.width, self.out_dim))
    return x @ proj.astype(x.dtype)


def normalize_pixels(chw_uint8: jax.Array, dtype=jnp.float32) -> jax.Array:
  """uint8 [..., 3, H, W] -> normalised float [..., H, W, 3] (divide by 255, then mean/std)."""
  x = jnp.moveaxis(chw_uint8, -3, -1).astype(jnp.float32) / 255.0
  return ((x - jnp.asarray(PIXEL_MEAN)) / jnp.asarray(PIXEL_STD)).astype(dtype)


class ObjectEncoder(nn.Module):
  """Crop ViT + per-view bbox MLP + per-view fusion (§3.5).

  Inputs: crops uint8 [..., V, N, 3, 32, 32], bbox int/float [..., V, N, 4] in pixels
  ([x_c, y_c, h, w]), obj_mask bool [..., V, N]. Output tokens [..., V*N, E] (front slots, then
  top) and mask bool [..., V*N]. Padding slots are encoded like any slot (black crop, zero box)
  and excluded only through the mask, as in the released code.
  """

  embed_dim: int
  vit_width: int = 768
  vit_layers: int = 4
  vit_heads: int = 24
  vit_output_dim: int = 768
  bbox_hidden: int = 768
  patch: int = 16
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, crops, bbox, obj_mask):
    lead, n_views, n = crops.shape[:-5], crops.shape[-5], crops.shape[-4]
    if n_views != len(VIEWS) or crops.shape[-3:] != (3, CROP, CROP):
      raise ValueError(f"crops must be [..., {len(VIEWS)}, N, 3, {CROP}, {CROP}], got {crops.shape}")
    vit = ViT(self.vit_width, self.vit_layers, self.vit_heads, self.patch, self.vit_output_dim,
              "cls", self.dtype, name="vit")
    feats = vit(normalize_pixels(crops, self.dtype).reshape(-1, CROP, CROP, 3))
    feats = feats.reshape(*lead, n_views, n, self.vit_output_dim)
    box = jnp.swapaxes(bbox.astype(jnp.float32) / jnp.asarray(BBOX_DIVISORS), -2, -3)
    b = StackedMLP(n_views, self.bbox_hidden, self.bbox_hidden, 2, dtype=self.dtype,
                   name="bbox_mlp")(box)  # [..., N, V, 768], one MLP per view
    f = jnp.concatenate([jnp.swapaxes(feats, -2, -3), b.astype(feats.dtype)], -1)
    tokens = StackedMLP(n_views, 0, self.embed_dim, 0, last_init=torch_linear, dtype=self.dtype,
                        name="fusion")(f)  # per-view Linear(768 + 768 -> E)
    tokens = jnp.swapaxes(tokens, -2, -3).reshape(*lead, n_views * n, self.embed_dim)
    return tokens, obj_mask.reshape(*lead, n_views * n)
