"""``dinov2``: DINOv2 patch features through Hugging Face ``transformers`` (the paper's VFM).

``dinov2:giant`` (or small/base/large) loads ``facebook/dinov2-<size>`` from the local Hugging Face
cache or the hub; ``dinov2:/dir`` loads a local ``save_pretrained`` directory (``config.json`` +
``model.safetensors``).  Models with register tokens (``Dinov2WithRegistersModel``,
``facebook/dinov2-with-registers-*``) work too.

Real DINOv2 weights (the hub is not reachable from every machine): on a machine with internet::

    pip install -U "huggingface_hub[cli]"
    huggingface-cli download facebook/dinov2-giant --local-dir /data/weights/dinov2-giant
    # (or: hf download facebook/dinov2-giant --local-dir /data/weights/dinov2-giant)

copy that directory (``config.json`` + ``model.safetensors``) to the target machine and select it
with ``--appearance dinov2:/data/weights/dinov2-giant`` (Python: ``make_backend("dinov2:/data/...")``).

Input: RGB resized to ``input_size`` (default 448, a multiple of 14; the position embeddings are
interpolated by the model), ImageNet mean/std normalisation.  Output: the last layer's patch tokens
(after the final LayerNorm), CLS and register tokens dropped, reshaped to (G, H'/14, W'/14).  Patch
``j`` covers working-image pixels ``14 j .. 14 j + 13``: stride 14, offset 6.5.
"""

from __future__ import annotations

import hashlib
import os

import numpy as np
import torch

from flose.errors import FloseInputError
from flose.features.appearance.backend import BaseBackend

SIZES = {s: f"facebook/dinov2-{s}" for s in ("small", "base", "large", "giant")}
#: Architecture of the official checkpoints (``Dinov2Config`` kwargs), e.g. to time a random-weight model.
ARCHS = {
    "small": dict(hidden_size=384, num_hidden_layers=12, num_attention_heads=6),
    "base": dict(hidden_size=768, num_hidden_layers=12, num_attention_heads=12),
    "large": dict(hidden_size=1024, num_hidden_layers=24, num_attention_heads=16),
    "giant": dict(hidden_size=1536, num_hidden_layers=40, num_attention_heads=24, use_swiglu_ffn=True),
}
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class Dinov2Backend(BaseBackend):
    """arg: a size (small/base/large/giant), a hub name or a local directory; default giant.

    dtype: "float32" (default) or "float16"/"bfloat16" (GPU).  device: default cuda if available.
    """

    name = "dinov2"
    offset = 6.5

    def __init__(self, arg: str | None = None, input_size: int = 448, device: str | None = None,
                 dtype: str = "float32", batch_size: int = 4, model=None):
        src = SIZES.get(arg or "giant", arg)
        self.source = src
        if model is None:  # else: an already built transformers Dinov2 model (tests, benchmarks)
            try:  # transformers is optional and slow to import: only when this backend is built
                from transformers import AutoModel
            except ImportError:
                raise FloseInputError(None, "the dinov2 appearance backend needs the package transformers",
                                      "pip install transformers", field="appearance") from None
            try:
                model = AutoModel.from_pretrained(src)
            except (OSError, ValueError) as exc:
                raise FloseInputError(src, f"cannot load DINOv2 weights ({type(exc).__name__})",
                                      f"on a machine with internet run `huggingface-cli download {SIZES['giant']} --local-dir DIR`, "
                                      "copy DIR here and use --appearance dinov2:DIR", field="appearance") from None
        cfg = model.config
        if not str(getattr(cfg, "model_type", "")).startswith("dinov2"):
            raise FloseInputError(src, f"not a DINOv2 model (model_type={cfg.model_type!r})", "point to a dinov2 checkpoint",
                                  field="appearance")
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        self.torch_dtype = getattr(torch, dtype)
        self.model = model.eval().to(self.device, self.torch_dtype)
        self.patch = int(cfg.patch_size)
        self.stride = float(self.patch)
        self.offset = (self.patch - 1) / 2.0
        self.size_multiple = self.patch
        self.n_prefix = 1 + int(getattr(cfg, "num_register_tokens", 0) or 0)
        self.dim = int(cfg.hidden_size)
        self.input_size = max(self.patch, int(round(int(input_size) / self.patch)) * self.patch)
        self.batch_size = int(batch_size)
        self._mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
        self._std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
        h = hashlib.sha256(str(os.path.basename(str(src).rstrip("/"))).encode())
        sd = self.model.state_dict()
        for k in ("embeddings.patch_embeddings.projection.weight", "layernorm.weight", "layernorm.bias"):
            if k in sd:
                h.update(sd[k].detach().float().cpu().numpy().tobytes())
        self._fp = f"{cfg.model_type}-{self.dim}-{dtype}-{h.hexdigest()[:16]}"

    def _fingerprint(self) -> str:
        return self._fp

    def _forward(self, x) -> np.ndarray:
        B, _, H, W = x.shape
        h, w = H // self.patch, W // self.patch
        x = ((x - self._mean) / self._std).to(self.device, self.torch_dtype)
        with torch.inference_mode():
            tok = self.model(pixel_values=x).last_hidden_state  # (B, prefix + h*w, G)
            tok = tok[:, self.n_prefix:, :]
            if tok.shape[1] != h * w:
                raise RuntimeError(f"expected {h * w} patch tokens, got {tok.shape[1]}")
            return tok.reshape(B, h, w, -1).permute(0, 3, 1, 2).float().cpu().numpy()
