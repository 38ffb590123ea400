"""Write a trained peft LoRA checkpoint as a GGUF LoRA adapter for llama.cpp.

Layout (as llama.cpp's own ``convert_lora_to_gguf.py``): ``general.type = adapter``,
``adapter.type = lora``, ``adapter.lora.alpha``; per target weight ``<gguf>.weight.lora_a``
(r x in) and ``.lora_b`` (out x r), float32. llama.cpp applies ``alpha / r * scale``,
which is peft's scaling. For llama-architecture models the HF→GGUF conversion permutes
the rows of the Q and K projections (rotary layout); the LoRA B matrices of q_proj and
k_proj (their output side) get the same row permutation here.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

from controlagent.finetune.data import FinetuneError
from controlagent.finetune.train import META

MODULES = {
    "self_attn.q_proj": "attn_q", "self_attn.k_proj": "attn_k", "self_attn.v_proj": "attn_v",
    "self_attn.o_proj": "attn_output", "mlp.gate_proj": "ffn_gate", "mlp.up_proj": "ffn_up",
    "mlp.down_proj": "ffn_down",
}
_KEY = re.compile(r"^(?:base_model\.model\.)?model\.layers\.(\d+)\.(.+)\.lora_([AB])(?:\.default)?\.weight$")


def permute_rows(w: Any, n_head: int, n_head_kv: int | None = None) -> Any:
    """convert_hf_to_gguf's ``LlamaModel.permute`` applied to the rows of `w` (numpy)."""
    if n_head_kv is not None and n_head != n_head_kv:
        n_head = n_head_kv
    return (w.reshape(n_head, 2, w.shape[0] // n_head // 2, *w.shape[1:]).swapaxes(1, 2).reshape(w.shape))


def gguf_name(hf_module: str, layer: int) -> str:
    if hf_module not in MODULES:
        raise FinetuneError(f"no GGUF name for LoRA target {hf_module!r} (known: {', '.join(MODULES)})")
    return f"blk.{layer}.{MODULES[hf_module]}.weight"


def lora_tensors(checkpoint: Path) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    """(GGUF tensors, adapter config, controlagent meta) of a checkpoint folder."""
    import numpy as np
    from safetensors.numpy import load_file

    cfg_file, weights, meta_file = (checkpoint / n for n in ("adapter_config.json", "adapter_model.safetensors", META))
    if not (cfg_file.is_file() and weights.is_file() and meta_file.is_file()):
        raise FinetuneError(f"{checkpoint} is not a finetune checkpoint (adapter_config.json, "
                            f"adapter_model.safetensors, {META})")
    config = json.loads(cfg_file.read_text("utf-8"))
    meta = json.loads(meta_file.read_text("utf-8"))
    if config.get("use_rslora") or config.get("use_dora"):
        raise FinetuneError("rsLoRA/DoRA adapters cannot be exported to llama.cpp's LoRA format")
    arch = meta["architecture"]
    permute = arch.get("model_type") in ("llama", "mistral")
    out: dict[str, Any] = {}
    for key, value in load_file(str(weights)).items():
        m = _KEY.match(key)
        if not m:
            raise FinetuneError(f"unexpected tensor {key!r} in {weights}")
        layer, module, ab = int(m.group(1)), m.group(2), m.group(3)
        value = np.ascontiguousarray(value.astype(np.float32))
        if ab == "B" and permute and module == "self_attn.q_proj":
            value = permute_rows(value, arch["n_head"], arch["n_head"])
        elif ab == "B" and permute and module == "self_attn.k_proj":
            value = permute_rows(value, arch["n_head"], arch["n_head_kv"])
        out[f"{gguf_name(module, layer)}.lora_{ab.lower()}"] = np.ascontiguousarray(value)
    return out, config, meta


def export(checkpoint: str | Path, out: str | Path) -> Path:
    """Write the GGUF adapter; returns its path."""
    import gguf

    from controlagent.models import resolve_model

    checkpoint, out = Path(checkpoint), Path(out)
    tensors, config, meta = lora_tensors(checkpoint)
    arch_name = gguf.GGUFReader(str(resolve_model(meta["base"]).path)).get_field("general.architecture")
    arch = bytes(arch_name.parts[arch_name.data[0]]).decode() if arch_name else "llama"
    out.parent.mkdir(parents=True, exist_ok=True)
    writer = gguf.GGUFWriter(str(out), arch=arch)
    writer.add_string("general.type", "adapter")
    writer.add_string("adapter.type", "lora")
    writer.add_float32("adapter.lora.alpha", float(config["lora_alpha"]))
    writer.add_string("controlagent.base", meta["base"])
    writer.add_string("controlagent.base_sha256", meta["base_sha256"])
    for name in sorted(tensors):
        writer.add_tensor(name, tensors[name])
    writer.write_header_to_file()
    writer.write_kv_data_to_file()
    writer.write_tensors_to_file()
    writer.close()
    return out


def register(name: str, adapter: str | Path, checkpoint: str | Path, replace: bool = False) -> dict[str, Any]:
    """Register the adapter for its base model, with a provenance file beside it."""
    from controlagent.models import add_model

    meta = json.loads((Path(checkpoint) / META).read_text("utf-8"))
    entry = add_model(name, adapter, adapter_for=meta["base"], replace=replace)
    provenance = {"name": name, "adapter": str(Path(adapter).resolve()), "sha256": entry.sha256, "base": meta["base"],
                  "base_sha256": meta["base_sha256"], "checkpoint": str(Path(checkpoint).resolve()),
                  "step": meta["step"], "recipe": meta["recipe"], "dataset": meta["dataset"]}
    Path(adapter).with_suffix(".provenance.json").write_text(json.dumps(provenance, indent=2) + "\n", "utf-8")
    return provenance
