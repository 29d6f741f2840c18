"""A fused forward of open_clip's ViT image tower, for the reward path and the LoRA update.

It reads the weights of the open_clip ``VisionTransformer`` (with peft's LoRA layers in it) and runs the same
computation as the module, with fewer and larger kernels:

- attention straight through ``F.scaled_dot_product_attention`` on views of the packed qkv projection (flash /
  memory-efficient kernels, forward and backward), no ``nn.MultiheadAttention`` dispatch;
- the last block for the class token only (the head reads nothing else): same result, ~7 % less work;
- inference (``features``): LoRA merged into a copy of the MLP weights (refreshed by the reward model after each
  update), c_fc's bias + GELU in the GEMM epilogue (cuBLASLt), optionally float8 MLP GEMMs with row-wise
  scales (``torch._scaled_mm``, Hopper), optionally ``torch.compile``; CUDA graphs are added by ``GraphCache``;
- training (``features_train``): frozen weights in the compute dtype, the adapters' float32 weights cast per
  call so gradients land in float32, dropout on the adapters' input as peft does, no autocast.

Architectures it does not cover (timm towers such as SigLIP2, attention pooling, patch dropout in training)
are reported by ``fused_support`` and the reward model falls back to the module forward.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["FastPathConfig", "fused_support", "FusedTower", "GraphCache"]

FP8_MAX = 448.0  # largest finite float8_e4m3fn


@dataclass(frozen=True)
class FastPathConfig:
    """How ``RewardModel.reward`` runs the image tower (the training path only uses ``fused``)."""

    fused: bool = True
    """Use the fused functional forward where the architecture allows (else open_clip's module forward)."""
    cuda_graph: bool = True
    """Capture the no-grad reward path as a CUDA graph per batch shape (CUDA only)."""
    gelu_epilogue: bool = True
    """Fuse c_fc's bias and GELU into the GEMM (on CUDA cuBLASLt's GELU is the tanh approximation)."""
    fp8: bool = False
    """Run the MLP GEMMs of the reward path in float8 e4m3 with row-wise scales (needs H100-class GPUs)."""
    fp8_attention: bool = False
    """Also run the qkv and attention-output GEMMs in float8 (only with ``fp8``)."""
    compile: bool = False
    """``torch.compile`` the fused inference forward (fuses norms, activations and float8 casts)."""
    max_batch: int = 1024
    """Largest batch run at once by ``reward``; bigger batches are split into chunks of this size."""
    max_graphs: int = 8
    """Most CUDA graphs kept (one per batch shape and dtype); further shapes run without a graph."""

    def __post_init__(self):
        if self.max_batch < 1 or self.max_graphs < 0:
            raise ValueError("max_batch must be >= 1 and max_graphs >= 0")
        if self.fp8_attention and not self.fp8:
            raise ValueError("fp8_attention needs fp8=True")


def fused_support(visual: nn.Module) -> str | None:
    """None if ``FusedTower`` can run ``visual``, else the reason it cannot."""
    if type(visual).__name__ != "VisionTransformer" or not hasattr(visual, "transformer"):
        return f"image tower {type(visual).__name__} is not open_clip's VisionTransformer"
    if getattr(visual, "attn_pool", None) is not None:
        return "attention pooling"
    if getattr(visual, "pool_type", "tok") not in ("tok", "avg"):
        return f"pool type {visual.pool_type!r}"
    if getattr(visual, "output_tokens", False):
        return "output_tokens"
    if not isinstance(visual.patch_dropout, nn.Identity):
        return "patch dropout"
    for i, blk in enumerate(visual.transformer.resblocks):
        if type(blk).__name__ != "ResidualAttentionBlock" or hasattr(blk, "ln_1_kv"):
            return f"block {i} is {type(blk).__name__}"
        attn = blk.attn
        if not isinstance(attn, nn.MultiheadAttention) or not attn._qkv_same_embed_dim or attn.in_proj_bias is None:
            return f"block {i}: attention layout"
        if attn.dropout != 0.0 or attn.bias_k is not None:
            return f"block {i}: attention dropout or kv bias"
        act = blk.mlp.gelu
        if not (isinstance(act, nn.GELU) or type(act).__name__ == "QuickGELU"):
            return f"block {i}: activation {type(act).__name__}"
        for ln in (blk.ln_1, blk.ln_2):
            if not isinstance(ln, nn.LayerNorm):
                return f"block {i}: norm {type(ln).__name__}"
    return None


def _base(layer: nn.Module) -> nn.Linear:
    return layer.base_layer if hasattr(layer, "base_layer") else layer


def _is_lora(layer: nn.Module) -> bool:
    return hasattr(layer, "lora_A") and "default" in layer.lora_A


def _dropout_p(layer: nn.Module) -> float:
    drop = layer.lora_dropout["default"]
    return float(drop.p) if isinstance(drop, nn.Dropout) else 0.0


def _layer_scale(ls: nn.Module) -> torch.Tensor | None:
    return None if isinstance(ls, nn.Identity) else ls.gamma


def _quantize_rows(x2d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    # Row-wise (per token / per output channel) symmetric float8 e4m3: x ~= q * scale.
    amax = torch.linalg.vector_norm(x2d, ord=float("inf"), dim=1, keepdim=True).float().clamp_min(1e-12)
    scale = amax / FP8_MAX
    scaled = x2d * (1.0 / scale).to(x2d.dtype)
    # clamp: rounding of the product can step past the largest finite e4m3 value
    return scaled.clamp_(-FP8_MAX, FP8_MAX).to(torch.float8_e4m3fn), scale


class _Linear:
    """One linear layer of the fused forward: frozen weight, optional LoRA, merged/float8 copies for inference."""

    def __init__(self, layer: nn.Module, master: torch.Tensor | None, fp8: bool):
        self.layer = layer
        self.base = _base(layer)
        self.lora = _is_lora(layer)
        # Weight of the inference path: its own storage when LoRA is merged into it, else the base weight.
        self.master = master if master is not None else self.base.weight
        self.merged = torch.empty_like(self.base.weight) if self.lora else self.base.weight
        self.fp8 = fp8
        if fp8:
            n, k = self.base.weight.shape
            self.w_q = torch.empty((n, k), dtype=torch.float8_e4m3fn, device=self.base.weight.device)
            self.w_scale = torch.empty((1, n), dtype=torch.float32, device=self.base.weight.device)

    @torch.no_grad()
    def refresh(self) -> None:
        """Recompute the inference weights from the float32 master and the current adapters (in place)."""
        if self.lora:
            a = self.layer.lora_A["default"].weight.float()
            b = self.layer.lora_B["default"].weight.float()
            delta = (b @ a) * float(self.layer.scaling["default"])
            # Merging in float32 then rounding keeps small updates statistically (the master's sub-ulp part
            # varies from weight to weight); merging into the rounded weight would drop them.
            self.merged.copy_(self.master.float() + delta)
        if self.fp8:
            q, scale = _quantize_rows(self.merged.float())
            self.w_q.copy_(q)
            self.w_scale.copy_(scale.t())

    def infer(self, x: torch.Tensor, gelu_epilogue: bool = False) -> torch.Tensor:
        """y = x W^T + b with the merged weight (float8 if enabled); optional fused exact-or-tanh GELU."""
        shape = x.shape
        x2d = x.reshape(-1, shape[-1])
        bias = self.base.bias
        if self.fp8:
            q, scale = _quantize_rows(x2d)
            y = torch._scaled_mm(
                q, self.w_q.t(), scale_a=scale, scale_b=self.w_scale,
                bias=None if bias is None else bias.to(x.dtype), out_dtype=x.dtype, use_fast_accum=x.is_cuda,
            )
            if gelu_epilogue:
                y = F.gelu(y)
        elif gelu_epilogue and bias is not None:
            y = torch._addmm_activation(bias, x2d, self.merged.t(), use_gelu=True)
        else:
            y = F.linear(x2d, self.merged, bias)
            if gelu_epilogue:
                y = F.gelu(y)
        return y.view(*shape[:-1], y.shape[-1])

    def train(self, x: torch.Tensor) -> torch.Tensor:
        """y = x W0^T + b + s * dropout(x) A^T B^T, gradients to the float32 A and B only."""
        y = F.linear(x, self.base.weight, self.base.bias)
        if not self.lora:
            return y
        a = self.layer.lora_A["default"].weight.to(x.dtype)
        b = self.layer.lora_B["default"].weight.to(x.dtype)
        p = _dropout_p(self.layer)
        xd = F.dropout(x, p, training=True) if p > 0 else x
        z = F.linear(xd, a)
        scale = float(self.layer.scaling["default"])
        shape = y.shape
        out = torch.addmm(y.reshape(-1, shape[-1]), z.reshape(-1, z.shape[-1]), b.t(), alpha=scale)
        return out.view(shape)


class FusedTower:
    """The image tower's forward as plain tensor ops over the module's own parameters.

    ``masters`` maps id(base weight) -> float32 copy used for merging when the tower runs in a lower precision.
    """

    def __init__(self, visual: nn.Module, masters: dict[int, torch.Tensor], config: FastPathConfig):
        reason = fused_support(visual)
        if reason is not None:
            raise ValueError(f"the fused forward does not cover this image tower: {reason}")
        self.visual = visual
        self.config = config
        self.heads = visual.transformer.resblocks[0].attn.num_heads
        self.blocks = []
        for blk in visual.transformer.resblocks:
            mlp = blk.mlp
            act = mlp.gelu
            exact_gelu = isinstance(act, nn.GELU) and act.approximate == "none"
            self.blocks.append(
                dict(
                    blk=blk,
                    fc=_Linear(mlp.c_fc, masters.get(id(_base(mlp.c_fc).weight)), config.fp8),
                    proj=_Linear(mlp.c_proj, masters.get(id(_base(mlp.c_proj).weight)), config.fp8),
                    qkv=_AttnLinear(blk.attn.in_proj_weight, blk.attn.in_proj_bias, config.fp8_attention),
                    out=_AttnLinear(blk.attn.out_proj.weight, blk.attn.out_proj.bias, config.fp8_attention),
                    act=act,
                    exact_gelu=exact_gelu,
                    ls1=_layer_scale(blk.ls_1),
                    ls2=_layer_scale(blk.ls_2),
                )
            )
        self.class_token_only = visual.pool_type == "tok"
        """Whether the last block runs for the class token alone (the head reads nothing else)."""
        self._infer_fn = self._features_eager
        if config.compile:
            self._infer_fn = torch.compile(self._features_eager, dynamic=False)
        self.refresh()

    def refresh(self) -> None:
        """Re-merge the adapters into the inference weights (call after the adapters change)."""
        for b in self.blocks:
            b["fc"].refresh()
            b["proj"].refresh()
            b["qkv"].refresh()
            b["out"].refresh()

    # -- shared pieces ------------------------------------------------------------------------------------------

    def _embed(self, x: torch.Tensor) -> torch.Tensor:
        v = self.visual
        x = F.conv2d(x, v.conv1.weight, stride=v.conv1.stride)  # (V, D, gh, gw)
        x = x.flatten(2).transpose(1, 2)  # (V, N, D)
        pos = v.positional_embedding.to(x.dtype)
        cls = (v.class_embedding.to(x.dtype) + pos[0]).expand(x.shape[0], 1, -1)
        x = torch.cat([cls, x + pos[1:]], dim=1)
        return v.ln_pre(x) if not isinstance(v.ln_pre, nn.Identity) else x

    def _attention(self, h: torch.Tensor, b: dict, train: bool) -> torch.Tensor:
        n, length, width = h.shape
        qkv = b["qkv"](h, train)  # (V, L, 3D)
        qkv = qkv.view(n, length, 3, self.heads, width // self.heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)  # (V, heads, L, head_dim), strided views of the packed projection
        a = F.scaled_dot_product_attention(q, k, v)
        a = a.transpose(1, 2).reshape(n, length, width)
        return b["out"](a, train)

    def _class_token_attention(self, h: torch.Tensor, b: dict, train: bool) -> torch.Tensor:
        # The last block only feeds the class token to the head: its query, attention output and MLP are needed
        # for that token alone (keys and values still for all), the same result for ~1/12 less work.
        n, length, width = h.shape
        heads, head_dim = self.heads, width // self.heads
        q = b["qkv"].rows(h[:, :1], 0, width).view(n, 1, heads, head_dim).transpose(1, 2)
        kv = b["qkv"].rows(h, width, 3 * width).view(n, length, 2, heads, head_dim).permute(2, 0, 3, 1, 4)
        k, v = kv.unbind(0)
        a = F.scaled_dot_product_attention(q, k, v)  # (V, heads, 1, head_dim)
        return b["out"](a.transpose(1, 2).reshape(n, 1, width), train)

    def _head(self, x: torch.Tensor) -> torch.Tensor:
        v = self.visual
        if v.pool_type == "tok":
            pooled = v.ln_post(x[:, 0])  # the norm is per token: only the class token's is needed
        elif v.final_ln_after_pool:
            pooled = v.ln_post(x[:, 1:].mean(dim=1))
        else:
            pooled = v.ln_post(x)[:, 1:].mean(dim=1)
        if v.proj is not None:
            pooled = pooled @ v.proj.to(pooled.dtype)
        return pooled

    # -- the two forwards ---------------------------------------------------------------------------------------

    def _blocks(self, x: torch.Tensor, train: bool) -> torch.Tensor:
        epilogue = self.config.gelu_epilogue and not train
        last = len(self.blocks) - 1
        for i, b in enumerate(self.blocks):
            blk = b["blk"]
            if i == last and self.class_token_only:
                a = self._class_token_attention(blk.ln_1(x), b, train)
                x = x[:, :1]
            else:
                a = self._attention(blk.ln_1(x), b, train)
            x = x + (a * b["ls1"] if b["ls1"] is not None else a)
            h = blk.ln_2(x)
            if train:
                h = b["act"](b["fc"].train(h))
                m = b["proj"].train(h)
            else:
                h = b["fc"].infer(h, gelu_epilogue=True) if epilogue and b["exact_gelu"] else b["act"](b["fc"].infer(h))
                m = b["proj"].infer(h)
            x = x + (m * b["ls2"] if b["ls2"] is not None else m)
        return x

    def _features_eager(self, pixels: torch.Tensor) -> torch.Tensor:
        return self._head(self._blocks(self._embed(pixels), train=False)).float()

    def features(self, pixels: torch.Tensor) -> torch.Tensor:
        """Image embeddings (V, E) in float32, adapters merged, no autograd graph."""
        with torch.no_grad():
            return self._infer_fn(pixels)

    def features_train(self, pixels: torch.Tensor) -> torch.Tensor:
        """Image embeddings (V, E) in float32 with autograd through the adapters; adapter dropout active."""
        return self._head(self._blocks(self._embed(pixels), train=True)).float()


class _AttnLinear:
    """qkv / output projection of the attention: frozen (never adapted), optionally float8 for inference."""

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor | None, fp8: bool):
        self.weight, self.bias, self.fp8 = weight, bias, fp8
        if fp8:
            n, k = weight.shape
            self.w_q = torch.empty((n, k), dtype=torch.float8_e4m3fn, device=weight.device)
            self.w_scale = torch.empty((1, n), dtype=torch.float32, device=weight.device)

    @torch.no_grad()
    def refresh(self) -> None:
        if self.fp8:
            q, scale = _quantize_rows(self.weight.float())
            self.w_q.copy_(q)
            self.w_scale.copy_(scale.t())

    def rows(self, x: torch.Tensor, start: int, stop: int) -> torch.Tensor:
        """Output features start..stop only (the class-token block's q, or its k and v), in the compute dtype."""
        return F.linear(x, self.weight[start:stop], None if self.bias is None else self.bias[start:stop])

    def __call__(self, x: torch.Tensor, train: bool) -> torch.Tensor:
        if self.fp8 and not train:
            shape = x.shape
            q, scale = _quantize_rows(x.reshape(-1, shape[-1]))
            y = torch._scaled_mm(
                q, self.w_q.t(), scale_a=scale, scale_b=self.w_scale,
                bias=None if self.bias is None else self.bias.to(x.dtype), out_dtype=x.dtype, use_fast_accum=x.is_cuda,
            )
            return y.view(*shape[:-1], y.shape[-1])
        return F.linear(x, self.weight, self.bias)


class GraphCache:
    """Replays ``fn(x)`` from CUDA graphs, one per (shape, dtype) of ``x``, captured on first use.

    Inputs are copied into the graph's static buffer; the returned tensor is the graph's static output (valid
    until the next call with that shape). Tensors ``fn`` reads besides ``x`` must be updated in place.
    """

    def __init__(self, fn, max_graphs: int = 8, warmup: int = 2):
        self.fn = fn
        self.max_graphs = max_graphs
        self.warmup = warmup
        self.graphs: dict[tuple, tuple] = {}
        self.failure: str | None = None
        """Why capturing failed (graphs are then off for good and ``fn`` runs directly), else None."""

    def clear(self) -> None:
        self.graphs.clear()

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        key = (tuple(x.shape), x.dtype, x.device)
        entry = self.graphs.get(key)
        if entry is None:
            if len(self.graphs) >= self.max_graphs or self.failure is not None:
                return self.fn(x)
            try:
                entry = self._capture(x)
            except RuntimeError as e:  # e.g. an op that syncs with the host: same results without the graph
                self.failure = f"{type(e).__name__}: {e}"
                warnings.warn(f"CUDA graph capture of the reward path failed, running it without graphs: {self.failure}")
                torch.cuda.synchronize(x.device)
                return self.fn(x)
            self.graphs[key] = entry
        graph, static_in, static_out = entry
        static_in.copy_(x)
        graph.replay()
        return static_out

    def _capture(self, x: torch.Tensor) -> tuple:
        static_in = torch.empty(x.shape, dtype=x.dtype, device=x.device)
        static_in.copy_(x)
        side = torch.cuda.Stream(device=x.device)
        side.wait_stream(torch.cuda.current_stream(x.device))
        with torch.cuda.stream(side):
            for _ in range(self.warmup):  # cuBLAS workspaces, SDPA kernel choice, torch.compile
                self.fn(static_in)
        torch.cuda.current_stream(x.device).wait_stream(side)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            static_out = self.fn(static_in)
        return graph, static_in, static_out
