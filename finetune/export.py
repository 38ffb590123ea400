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

from controlagent.finetune.checkpoints import META
from controlagent.finetune.data import FinetuneError
from controlagent.finetune.export_target import provenance_path
from controlagent.protocols import DEFAULT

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
    config, meta = (read_json(f) for f in (cfg_file, meta_file))
    for key, kind in (("architecture", dict), ("base", str), ("base_sha256", str), ("step", int)):
        if not isinstance(meta.get(key), kind):
            raise FinetuneError(f"{meta_file}: {key!r} is missing or not a {kind.__name__}; not a checkpoint "
                                "finetune train wrote")
    if not isinstance(config.get("lora_alpha"), (int, float)):
        raise FinetuneError(f"{cfg_file}: 'lora_alpha' is missing or not a number")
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
        value = np.ascontiguousarray(value.astype(np.float32))  # permuted in float32, stored as asked
        if ab == "B" and permute and module == "self_attn.q_proj":
            value = permute_rows(value, arch["n_head"], arch["n_head"])
        elif ab == "B" and permute and module == "self_attn.k_proj":
            value = permute_rows(value, arch["n_head"], arch["n_head_kv"])
        out[f"{gguf_name(module, layer)}.lora_{ab.lower()}"] = np.ascontiguousarray(value)
    return out, config, meta


def read_json(path: Path) -> dict[str, Any]:
    """A checkpoint's JSON object file (FinetuneError naming it when it is not one)."""
    try:
        data = json.loads(path.read_text("utf-8"))
    except (OSError, ValueError, RecursionError) as exc:
        raise FinetuneError(f"{path}: not a readable JSON file ({exc})") from None
    if not isinstance(data, dict):
        raise FinetuneError(f"{path}: not a JSON object")
    return data


def unpermute_rows(w: Any, n_head: int, n_head_kv: int | None = None) -> Any:
    """The inverse of :func:`permute_rows` (GGUF row order back to Hugging Face's)."""
    if n_head_kv is not None and n_head != n_head_kv:
        n_head = n_head_kv
    return (w.reshape(n_head, w.shape[0] // n_head // 2, 2, *w.shape[1:]).swapaxes(1, 2).reshape(w.shape))


def adapter_state(adapter: str | Path, arch: dict[str, Any]) -> tuple[dict[str, Any], float]:
    """The peft state dict (float32 numpy) and ``lora_alpha`` of a GGUF LoRA adapter file.

    The inverse of :func:`lora_tensors`: a shipped adapter becomes the starting point of
    the next round of training (a recipe's ``init_adapter``). ``arch`` is a checkpoint
    meta's ``architecture`` (heads, for the Q/K row order).
    """
    import gguf
    import numpy as np

    try:
        reader = gguf.GGUFReader(str(adapter))
    except (OSError, ValueError) as exc:
        raise FinetuneError(f"cannot read {adapter} as a GGUF adapter: {exc}") from None
    field = reader.get_field("adapter.lora.alpha")
    if field is None or reader.get_field("adapter.type") is None:
        raise FinetuneError(f"{adapter} is not a GGUF LoRA adapter (no adapter.lora.alpha)")
    alpha = float(field.parts[field.data[0]][0])
    back = {v: k for k, v in MODULES.items()}
    permute = arch.get("model_type") in ("llama", "mistral")
    state: dict[str, Any] = {}
    for t in reader.tensors:
        m = re.fullmatch(r"blk\.(\d+)\.(\w+)\.weight\.lora_([ab])", t.name)
        if not m or m.group(2) not in back:
            raise FinetuneError(f"unexpected tensor {t.name!r} in {adapter}")
        module, ab = back[m.group(2)], m.group(3).upper()
        value = np.array(t.data, dtype=np.float32).reshape([int(n) for n in reversed(t.shape)])
        if ab == "B" and permute and module == "self_attn.q_proj":
            value = unpermute_rows(value, arch["n_head"], arch["n_head"])
        elif ab == "B" and permute and module == "self_attn.k_proj":
            value = unpermute_rows(value, arch["n_head"], arch["n_head_kv"])
        state[f"base_model.model.model.layers.{m.group(1)}.{module}.lora_{ab}.weight"] = value
    return state, alpha


def export(checkpoint: str | Path, out: str | Path, dtype: str = "f16", *, force: bool = False,
           register_as: str | None = None) -> Path:
    """Write the GGUF adapter (tensors in ``f16``, the default, or ``f32``); returns its path.

    ``out`` is checked first (:func:`controlagent.finetune.export_target.check_target`): an
    existing file is replaced only with ``force``, and never the checkpoint's own files, its
    base model or another registered file. The file is written beside ``out`` and renamed
    over it, so a failed export leaves what was there.
    """
    import gguf

    from controlagent.finetune.export_target import check_target, replace_atomically
    from controlagent.catalog.models import resolve_model

    if dtype not in ("f16", "f32"):
        raise FinetuneError(f"adapter dtype must be f16 or f32, got {dtype!r}")
    checkpoint, out = Path(checkpoint), Path(out)
    tensors, config, meta = lora_tensors(checkpoint)
    base = resolve_model(meta["base"])
    check_target(checkpoint, out, force=force, register_as=register_as, base=base.path)
    arch_name = gguf.GGUFReader(str(base.path)).get_field("general.architecture")
    arch = bytes(arch_name.parts[arch_name.data[0]]).decode() if arch_name else "llama"
    out.parent.mkdir(parents=True, exist_ok=True)
    with replace_atomically(out) as tmp:
        _write_gguf(tmp, arch, config, meta, tensors, dtype)
    return out


def _write_gguf(path: Path, arch: str, config: dict[str, Any], meta: dict[str, Any], tensors: dict[str, Any],
                dtype: str) -> None:
    """The GGUF adapter file itself (:func:`export` picks the path)."""
    import gguf
    import numpy as np

    writer = gguf.GGUFWriter(str(path), arch=arch)
    writer.add_string("general.type", "adapter")
    writer.add_string("adapter.type", "lora")
    writer.add_float32("adapter.lora.alpha", float(config["lora_alpha"]))
    writer.add_string("controlagent.base", meta["base"])
    writer.add_string("controlagent.base_sha256", meta["base_sha256"])
    for name in sorted(tensors):
        writer.add_tensor(name, tensors[name].astype(np.float16 if dtype == "f16" else np.float32))
    writer.write_header_to_file()
    writer.write_kv_data_to_file()
    writer.write_tensors_to_file()
    writer.close()


def portable(value: Any) -> Any:
    """``value`` with every absolute path made relative to the working directory, or cut to
    its last part when it lies elsewhere: a provenance file ships, so it names no machine path.

    >>> import os
    >>> portable({"a": [os.path.join(os.getcwd(), "runs", "x")], "b": "/elsewhere/bin/controlagent eval"})
    {'a': ['runs/x'], 'b': 'controlagent eval'}
    >>> portable({os.path.join(os.getcwd(), "runs", "t"): 1})  # keys too (a dataset's sources)
    {'runs/t': 1}
    """
    if isinstance(value, dict):
        return {portable(k): portable(v) for k, v in value.items()}
    if isinstance(value, list):
        return [portable(v) for v in value]
    if isinstance(value, str) and value.startswith("/"):
        head, _, rest = value.partition(" ")
        path = Path(head)
        short = str(path.relative_to(Path.cwd())) if path.is_relative_to(Path.cwd()) else path.name
        return f"{short} {rest}" if rest else short
    return value


def provenance(name: str, adapter: str | Path, checkpoint: str | Path) -> dict[str, Any]:
    """Where an exported adapter came from: file hash, base, recipe, data, training record.

    The training record covers every segment of a resumed run: ``train_seconds`` in all,
    ``segments`` (start step, end step, seconds), the last ten training losses, and the
    validation loss at each checkpoint (``val_losses``) and at the end (``final_val_loss``).
    """
    from controlagent.catalog.file_checks import sha256_file

    meta = read_json(Path(checkpoint) / META)
    stats = (meta.get("dataset") or {}).get("stats") or {}
    return portable({"name": name, "file": Path(adapter).name, "sha256": sha256_file(Path(adapter)), "base": meta["base"],
            "base_sha256": meta["base_sha256"], "step": meta["step"], "final_losses": meta.get("losses", [])[-10:],
            "final_val_loss": meta.get("val_loss"), "val_losses": meta.get("val_losses", []),
            "train_seconds": meta.get("train_seconds"), "segments": meta.get("segments"), "recipe": meta.get("recipe"),
            "teacher_seeds": stats.get("teacher_seeds", []), "protocols": stats.get("protocols", [DEFAULT.name]),
            "init_adapter": meta.get("init_adapter"), "dataset": meta.get("dataset")})


def write_provenance(name: str, adapter: str | Path, checkpoint: str | Path) -> dict[str, Any]:
    """Write ``NAME.provenance.json`` beside the adapter (atomically; a symlink there is replaced, not followed)."""
    from controlagent.outputs.files import write_text

    record = provenance(name, adapter, checkpoint)
    write_text(provenance_path(adapter), json.dumps(record, indent=2) + "\n")
    return record


def register(name: str, adapter: str | Path, checkpoint: str | Path, replace: bool = False) -> dict[str, Any]:
    """Register the adapter for its base model, with a provenance file beside it."""
    from controlagent.catalog.models import add_model

    meta = read_json(Path(checkpoint) / META)
    add_model(name, adapter, adapter_for=meta["base"], replace=replace)
    return write_provenance(name, adapter, checkpoint)


def record_scores(adapter: str, runs: dict[str, Path], command: list[str], label: str = "eval") -> Path:
    """Add the per-type ControlEval scores of ``runs`` (name -> run directory) to the adapter's
    provenance, under ``controleval[label]`` (one entry per evaluation folder)."""
    from controlagent.catalog.models import resolve_model
    from controleval import metrics
    from controleval.rundata import load_run

    path = provenance_path(resolve_model(adapter).path)
    if not path.is_file():
        raise FinetuneError(f"{path} does not exist; export the adapter with `controlagent finetune export` first")
    record = json.loads(path.read_text("utf-8"))
    scores = {}
    for name, run_dir in runs.items():
        run = load_run(run_dir)
        scores[name] = {"tasks": run.manifest["tasks"]["source"],
                        "asr": {t: s.asr for t, s in metrics.by_type(run.rows).items()},
                        "mean_iterations": {t: s.mean_iterations for t, s in metrics.by_type(run.rows).items()},
                        "rows": len(run.rows), "options": run.manifest["options"]}
    shown = [Path(command[0]).name, *command[1:]] if command else []  # the script's name, never its path
    record.setdefault("controleval", {})[label] = portable({"command": " ".join(shown), "runs": scores})
    path.write_text(json.dumps(record, indent=2) + "\n", "utf-8")
    return path
